//! Winograd minimal filtering (Lavin & Gray, 2016) for the float stride-1 convolutions the network
//! spends most of its work in: F(4×4, 3×3) or F(2×2, 3×3) for the 3×3 convolutions (36
//! multiplications per 4×4 outputs and channel pair instead of 144, or 16 per 2×2 instead of 36) and F(4, 5) for the GRU's 1×5 and 5×1 ones (8 instead of
//! 20). Per tile of outputs `d` is its input patch: `V = Bᵀ d B` (in 1-D `Bᵀ d`), then for each
//! position ξ of the patch a matrix product `M_ξ = V_ξ · U_ξ` over the channels (run by the direct
//! convolution's own tiles as a 1×1 convolution), then `Y = Aᵀ M A` (`Aᵀ M`), the bias and the ReLU.
//! `U = G g Gᵀ` (`G g`) is computed once, in f64, when the weights are packed. The direct convolution
//! stays the reference: the scalar path runs it, and the tests hold this one to it.

use super::conv::{conv_row, ConvElement, PackedConv};
use super::isa::{Halves, IsaToken};
use super::layout::Layout;
use super::microkernel::rows_per_tile;
use super::shape::ConvShape;
use rayon::prelude::*;
use std::ops::{Add, Mul, Range, Sub};

/// Elements of one task's buffers (transformed inputs and products of a run of tiles): 1 MiB in f32,
/// so that they stay in a core's L2 (2 MiB here) between being written and being read.
pub(super) const SLOT: usize = 256 * 1024;
/// Tasks a convolution is split into (each with its own slot); more than the cores of the machines
/// this is meant for, so that the last task does not leave a core idle for long.
const TASKS: usize = 4;

/// Elements of scratch `winograd_conv2d` needs (for any transformed convolution).
pub const SCRATCH: usize = TASKS * SLOT;

/// A multiple of every algorithm's tile height: a band of output rows that starts on a multiple of
/// it starts on a tile row.
pub const BAND_ALIGNMENT: usize = 4;

/// Fewest F(4×4, 3×3) tiles a slot must hold for a 3×3 convolution to use it rather than F(2×2, 3×3).
/// Its 36 positions leave room for few tiles per run when the channels are many, each product then
/// streams its weights for few rows, and its weights take 2.25 times the memory. Measured on the
/// network (f32, 436×1024, 2 threads): the encoders' 64- and 96-channel layers (56 and 37 tiles) saved
/// about 115 ms per frame for 8 MB; their 128-channel layer (28 tiles) 20 ms more for another 8 MB;
/// the update block's 3×3 convolutions (16–19 tiles) were no faster.
const LARGE_TILES_PER_RUN: usize = 32;

/// The fast algorithms, by the convolution shapes they apply to.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Algorithm {
    /// F(2×2, 3×3): 3×3 kernel, padding 1.
    F2x2K3x3,
    /// F(4×4, 3×3): 3×3 kernel, padding 1.
    F4x4K3x3,
    /// F(4, 5) along rows: 1×5 kernel, padding (0, 2).
    F4K1x5,
    /// F(4, 5) along columns: 5×1 kernel, padding (2, 0).
    F4K5x1,
}

/// The arithmetic a transform runs in: f32 for the float types, and for int8 (`qwinograd`) vectors
/// of channels in i16 or i32 modulo 2¹⁶ or 2³², where the transforms are exact.
pub(super) trait Ring:
    Copy + Default + Add<Output = Self> + Sub<Output = Self> + Mul<Output = Self>
{
}

impl Ring for f32 {}

/// One algorithm's tile geometry: `P` positions per input patch, `O` outputs per tile.
pub(super) trait Geometry<const P: usize, const O: usize> {
    /// Outputs per tile (rows, columns); the input patch (rows, columns) and where it starts
    /// relative to the tile's first output (the padding).
    const TILE: (usize, usize);
    const PATCH: (usize, usize);
    const PAD: (usize, usize);
}

/// One algorithm's transforms in ring `R`.
pub(super) trait Scheme<R: Ring, const P: usize, const O: usize>: Geometry<P, O> {
    /// `Bᵀ d B` of one patch (row-major), for `N` channels at once.
    fn input<const N: usize>(d: &[[R; N]; P]) -> [[R; N]; P];
    /// `Aᵀ M A` of one tile's products: its outputs, row-major.
    fn output<const N: usize>(m: &[[R; N]; P]) -> [[R; N]; O];
}

/// A 1-D transform `f` applied to the columns of an `I×I` patch (row-major, `N` channels at once) and
/// then to the rows of the result: the `O×O` patch `Fᵀ x F` (`P = I·I`, `Q = O·O`).
#[inline(always)]
pub(super) fn separable<
    R: Ring,
    const N: usize,
    const I: usize,
    const O: usize,
    const P: usize,
    const Q: usize,
>(
    x: &[[R; N]; P],
    f: impl Fn([R; I]) -> [R; O],
) -> [[R; N]; Q] {
    const { assert!(P == I * I && Q == O * O) };
    let mut y = [[R::default(); N]; Q];
    for l in 0..N {
        let mut t = [[R::default(); I]; O];
        for j in 0..I {
            let column = f(std::array::from_fn(|i| x[I * i + j][l]));
            for i in 0..O {
                t[i][j] = column[i];
            }
        }
        for (i, row) in t.iter().enumerate() {
            for (j, v) in f(*row).into_iter().enumerate() {
                y[O * i + j][l] = v;
            }
        }
    }
    y
}

struct F2x2K3x3;

/// `Bᵀ x` of F(2, 3) on the points 0, ±1, ∞.
#[inline(always)]
fn bt4([a, b, c, d]: [f32; 4]) -> [f32; 4] {
    [a - c, b + c, c - b, b - d]
}

/// `Aᵀ m` of F(2, 3).
#[inline(always)]
fn at4([a, b, c, d]: [f32; 4]) -> [f32; 2] {
    [a + b + c, b - c - d]
}

impl Geometry<16, 4> for F2x2K3x3 {
    const TILE: (usize, usize) = (2, 2);
    const PATCH: (usize, usize) = (4, 4);
    const PAD: (usize, usize) = (1, 1);
}

impl Scheme<f32, 16, 4> for F2x2K3x3 {
    #[inline(always)]
    fn input<const N: usize>(d: &[[f32; N]; 16]) -> [[f32; N]; 16] {
        separable(d, bt4)
    }

    #[inline(always)]
    fn output<const N: usize>(m: &[[f32; N]; 16]) -> [[f32; N]; 4] {
        separable(m, at4)
    }
}

/// `G` of F(2, 3) on the points 0, ±1, ∞.
const F2K3_G: [[f64; 3]; 4] = [
    [1.0, 0.0, 0.0],
    [0.5, 0.5, 0.5],
    [0.5, -0.5, 0.5],
    [0.0, 0.0, 1.0],
];

struct F4x4K3x3;

/// `Bᵀ x` of F(4, 3) on the points 0, ±1, ±2, ∞, its rows scaled to small integers (by 4, 6, 6, 24,
/// 24, 1; `F4K3_G` holds the inverse factors).
#[inline(always)]
fn bt6([x0, x1, x2, x3, x4, x5]: [f32; 6]) -> [f32; 6] {
    [
        4.0 * x0 - 5.0 * x2 + x4,
        4.0 * (x1 + x2) - (x3 + x4),
        4.0 * (x2 - x1) + (x3 - x4),
        2.0 * (x3 - x1) + (x4 - x2),
        2.0 * (x1 - x3) + (x4 - x2),
        4.0 * x1 - 5.0 * x3 + x5,
    ]
}

/// `Aᵀ m` of F(4, 3).
#[inline(always)]
fn at6([m0, m1, m2, m3, m4, m5]: [f32; 6]) -> [f32; 4] {
    let (even1, odd1) = (m1 + m2, m1 - m2);
    let (even2, odd2) = (m3 + m4, m3 - m4);
    [
        m0 + even1 + even2,
        odd1 + 2.0 * odd2,
        even1 + 4.0 * even2,
        odd1 + 8.0 * odd2 + m5,
    ]
}

impl Geometry<36, 16> for F4x4K3x3 {
    const TILE: (usize, usize) = (4, 4);
    const PATCH: (usize, usize) = (6, 6);
    const PAD: (usize, usize) = (1, 1);
}

impl Scheme<f32, 36, 16> for F4x4K3x3 {
    #[inline(always)]
    fn input<const N: usize>(d: &[[f32; N]; 36]) -> [[f32; N]; 36] {
        separable(d, bt6)
    }

    #[inline(always)]
    fn output<const N: usize>(m: &[[f32; N]; 36]) -> [[f32; N]; 16] {
        separable(m, at6)
    }
}

/// `G` of F(4, 3), scaled by the inverse of `bt6`'s row factors.
const F4K3_G: [[f64; 3]; 6] = [
    [0.25, 0.0, 0.0],
    [1.0 / 6.0, 1.0 / 6.0, 1.0 / 6.0],
    [1.0 / 6.0, -1.0 / 6.0, 1.0 / 6.0],
    [1.0 / 24.0, 1.0 / 12.0, 1.0 / 6.0],
    [1.0 / 24.0, -1.0 / 12.0, 1.0 / 6.0],
    [0.0, 0.0, 1.0],
];

/// `G x`, each sum in tap order (in f64 for the float types, exactly in i32 for int8).
pub(super) fn times<V, const R: usize, const K: usize>(g: &[[V; K]; R], x: [V; K]) -> [V; R]
where
    V: Copy + Default + Add<Output = V> + Mul<Output = V>,
{
    g.map(|row| {
        row.iter()
            .zip(x)
            .fold(V::default(), |sum, (&a, b)| sum + a * b)
    })
}

/// `G g Gᵀ` of one 3×3 kernel (row-major `R×R`).
pub(super) fn transform_3x3<V, const R: usize>(g: [V; 9], gm: &[[V; 3]; R]) -> Vec<V>
where
    V: Copy + Default + Add<Output = V> + Mul<Output = V>,
{
    // Columns first (R×3), then each row of that.
    let columns: [[V; R]; 3] = std::array::from_fn(|k| times(gm, [g[k], g[3 + k], g[6 + k]]));
    (0..R)
        .flat_map(|i| times(gm, [columns[0][i], columns[1][i], columns[2][i]]))
        .collect()
}

/// `transform_3x3` of a float kernel, in f64.
fn float_3x3<const R: usize>(g: &[f32], gm: &[[f64; 3]; R]) -> Vec<f32> {
    let g = std::array::from_fn(|i| f64::from(g[i]));
    transform_3x3(g, gm).into_iter().map(|v| v as f32).collect()
}

/// F(4, 5) on the interpolation points 0, ±1, ±2, ±½, ∞, with the rows of `Bᵀ` and the columns of
/// `Aᵀ` scaled to small integers (their fractions moved into `G`, which is applied once, in f64).
const F4K5_G: [[f64; 5]; 8] = {
    const fn row(p: f64, scale: f64) -> [f64; 5] {
        [
            scale,
            scale * p,
            scale * p * p,
            scale * p * p * p,
            scale * p * p * p * p,
        ]
    }
    [
        row(0.0, 0.25),
        row(1.0, 1.0 / 18.0),
        row(-1.0, 1.0 / 18.0),
        row(2.0, 1.0 / 360.0),
        row(-2.0, 1.0 / 360.0),
        row(0.5, 2.0 / 45.0),
        row(-0.5, 2.0 / 45.0),
        [0.0, 0.0, 0.0, 0.0, 0.25],
    ]
};

/// `G g` of one 5-tap kernel.
fn transform_5(g: &[f32]) -> Vec<f32> {
    times(&F4K5_G, std::array::from_fn(|k| f64::from(g[k])))
        .map(|v| v as f32)
        .to_vec()
}

/// F(4, 5) along rows (1×5 kernel, padding (0, 2)) or, `ALONG_COLUMNS`, along columns (5×1, (2, 0)):
/// the same 1-D transforms over the eight patch positions in order.
struct F4K5<const ALONG_COLUMNS: bool>;

impl<const ALONG_COLUMNS: bool> Geometry<8, 4> for F4K5<ALONG_COLUMNS> {
    const TILE: (usize, usize) = if ALONG_COLUMNS { (4, 1) } else { (1, 4) };
    const PATCH: (usize, usize) = if ALONG_COLUMNS { (8, 1) } else { (1, 8) };
    const PAD: (usize, usize) = if ALONG_COLUMNS { (2, 0) } else { (0, 2) };
}

impl<const ALONG_COLUMNS: bool> Scheme<f32, 8, 4> for F4K5<ALONG_COLUMNS> {
    #[inline(always)]
    fn input<const N: usize>(d: &[[f32; N]; 8]) -> [[f32; N]; 8] {
        let mut v = [[0f32; N]; 8];
        for l in 0..N {
            let [d0, d1, d2, d3, d4, d5, d6, d7] = std::array::from_fn(|k| d[k][l]);
            v[0][l] = 4.0 * (d0 - d6) + 21.0 * (d4 - d2);
            v[1][l] = 17.0 * (d3 + d4) - 4.0 * ((d1 + d2) + (d5 + d6));
            v[2][l] = 4.0 * ((d1 - d2) + (d5 - d6)) - 17.0 * (d3 - d4);
            v[3][l] = (2.0 * d1 + d2) - (10.0 * d3 + 5.0 * d4) + (8.0 * d5 + 4.0 * d6);
            v[4][l] = (d2 - 2.0 * d1) + (10.0 * d3 - 5.0 * d4) + (4.0 * d6 - 8.0 * d5);
            v[5][l] = (4.0 * d1 + 8.0 * d2) - (5.0 * d3 + 10.0 * d4) + (d5 + 2.0 * d6);
            v[6][l] = (8.0 * d2 - 4.0 * d1) + (5.0 * d3 - 10.0 * d4) + (2.0 * d6 - d5);
            v[7][l] = 4.0 * (d7 - d1) + 21.0 * (d3 - d5);
        }
        v
    }

    #[inline(always)]
    fn output<const N: usize>(m: &[[f32; N]; 8]) -> [[f32; N]; 4] {
        let mut y = [[0f32; N]; 4];
        for l in 0..N {
            let [m0, m1, m2, m3, m4, m5, m6, m7] = std::array::from_fn(|k| m[k][l]);
            let (even1, odd1) = (m1 + m2, m1 - m2);
            let (even2, odd2) = (m3 + m4, m3 - m4);
            let (even3, odd3) = (m5 + m6, m5 - m6);
            y[0][l] = m0 + even1 + even2 + 8.0 * even3;
            y[1][l] = odd1 + 2.0 * odd2 + 4.0 * odd3;
            y[2][l] = even1 + 4.0 * even2 + 2.0 * even3;
            y[3][l] = odd1 + 8.0 * odd2 + odd3 + m7;
        }
        y
    }
}

/// `U` of one output–input channel pair's kernel, position by position.
type KernelTransform = fn(&[f32]) -> Vec<f32>;

/// The transformed kernels of one convolution and its bias.
#[derive(Clone, Debug)]
pub struct Winograd {
    algorithm: Algorithm,
    cin: usize,
    cout: usize,
    /// `U_ξ` for each position, as a 1×1 f32 convolution `cin → cout` without bias: the transformed
    /// inputs and the products are f32 for every stored type.
    products: Vec<PackedConv<f32>>,
    bias: Vec<f32>,
}

impl Winograd {
    /// The transformed form of a convolution of `shape` (PyTorch weight order) for stored type `T`,
    /// when it has one.
    pub fn new<T: ConvElement>(
        shape: &ConvShape,
        weight: &[f32],
        bias: &[f32],
    ) -> Option<Winograd> {
        let s = shape;
        let (algorithm, positions, transform): (_, usize, KernelTransform) =
            match (s.kh, s.kw, s.pad_h, s.pad_w) {
                (3, 3, 1, 1) if SLOT / (36 * (s.cin + s.cout)) >= LARGE_TILES_PER_RUN => {
                    (Algorithm::F4x4K3x3, 36, |g| float_3x3(g, &F4K3_G))
                }
                (3, 3, 1, 1) => (Algorithm::F2x2K3x3, 16, |g| float_3x3(g, &F2K3_G)),
                (1, 5, 0, 2) => (Algorithm::F4K1x5, 8, transform_5),
                (5, 1, 2, 0) => (Algorithm::F4K5x1, 8, transform_5),
                _ => return None,
            };
        let worth_it = s.cout >= 16 && positions * (s.cin + s.cout) <= SLOT;
        if !(s.stride == 1 && worth_it) {
            return None;
        }
        let mut u = vec![0f32; positions * s.cout * s.cin];
        for (oi, g) in weight.chunks_exact(s.taps()).enumerate() {
            for (xi, v) in transform(g).into_iter().enumerate() {
                u[xi * s.cout * s.cin + oi] = v;
            }
        }
        let one = ConvShape::new(s.cout, s.cin, 1, 1, 1, 0, 0);
        Some(Winograd {
            algorithm,
            cin: s.cin,
            cout: s.cout,
            products: u
                .chunks_exact(s.cout * s.cin)
                .map(|u| PackedConv::pack(one, u, None))
                .collect(),
            bias: bias.to_vec(),
        })
    }

    /// Multiplies weights and bias by `factor` (as `PackedConv::scale_weights`).
    pub fn scale(&mut self, factor: f32) {
        self.products
            .iter_mut()
            .for_each(|p| p.scale_weights(factor));
        self.bias.iter_mut().for_each(|b| *b *= factor);
    }
}

impl Winograd {
    /// `a`'s outputs followed by `b`'s (see `PackedConv::concat_outputs`), when both are the same
    /// algorithm on the same input.
    pub fn concat(a: &Winograd, b: &Winograd) -> Option<Winograd> {
        (a.algorithm == b.algorithm && a.cin == b.cin).then(|| Winograd {
            algorithm: a.algorithm,
            cin: a.cin,
            cout: a.cout + b.cout,
            products: a
                .products
                .iter()
                .zip(&b.products)
                .map(|(x, y)| PackedConv::concat_outputs(x, y))
                .collect(),
            bias: [a.bias.as_slice(), &b.bias].concat(),
        })
    }
}

/// `out = act(conv(input))` for the convolution `w` was made from, output rows `rows` only (same
/// contract as `conv2d_rows`; `rows.start` a multiple of the tile height, so that every output comes
/// from the same tile as in the whole convolution); `scratch` holds at least `SCRATCH` elements.
#[allow(clippy::too_many_arguments)]
pub fn winograd_conv2d<T: ConvElement>(
    isa: IsaToken,
    w: &Winograd,
    input: &[T],
    il: Layout,
    out: &mut [T],
    ol: Layout,
    rows: Range<usize>,
    relu: bool,
    scratch: &mut [f32],
) {
    assert_eq!((il.c, ol.c), (w.cin, w.cout), "channels");
    assert_eq!(
        (il.h, il.w),
        (ol.h, ol.w),
        "a stride-1 convolution padded to keep the size"
    );
    assert!(rows.start <= rows.end && rows.end <= ol.h, "output rows");
    let band = rows.len() * ol.w * ol.stride;
    assert!(input.len() >= il.span() && out.len() >= band && scratch.len() >= SCRATCH);
    let job = Job {
        isa,
        w,
        input,
        il,
        // Outputs past the band are not written.
        ol: ol.with_rows(rows.end),
        relu,
    };
    let first = rows.start;
    match w.algorithm {
        Algorithm::F4x4K3x3 => run::<T, F4x4K3x3, 36, 16>(&job, first, out, scratch),
        Algorithm::F2x2K3x3 => run::<T, F2x2K3x3, 16, 4>(&job, first, out, scratch),
        Algorithm::F4K1x5 => run::<T, F4K5<false>, 8, 4>(&job, first, out, scratch),
        Algorithm::F4K5x1 => run::<T, F4K5<true>, 8, 4>(&job, first, out, scratch),
    }
}

/// What every task of one convolution shares.
struct Job<'a, T: ConvElement> {
    isa: IsaToken,
    w: &'a Winograd,
    input: &'a [T],
    il: Layout,
    ol: Layout,
    relu: bool,
}

/// Splits the tile rows from output row `first_row` to the end of `job.ol` into `TASKS` tasks, each
/// with its own output rows and slot, working through its tiles a run at a time.
fn run<T: ConvElement, S: Scheme<f32, P, O>, const P: usize, const O: usize>(
    job: &Job<T>,
    first_row: usize,
    out: &mut [T],
    scratch: &mut [f32],
) {
    // Float outputs depend on their tile's other values: a band's tiles must be the whole output's.
    assert_eq!(first_row % S::TILE.0, 0, "a band starts on a tile row");
    let geometry = RunGeometry {
        tile: S::TILE,
        ol: job.ol,
        first_row,
        fit: SLOT / (P * (job.w.cin + job.w.cout)),
        mr: rows_per_tile(job.isa.isa()),
    };
    for_each_run(geometry, out, scratch, |tiles, slot, target| {
        process::<T, S, P, O>(job, tiles, slot, target)
    });
}

/// How a transformed convolution's output is cut into runs of tiles: the tile's size, the output
/// (its rows from `first_row` on), how many tiles a slot holds and the product tile's rows.
pub(super) struct RunGeometry {
    pub tile: (usize, usize),
    pub ol: Layout,
    pub first_row: usize,
    pub fit: usize,
    pub mr: usize,
}

/// Splits the output rows of `g` from `first_row` on into tile rows (the first starting there) and
/// those into `TASKS` tasks, each with its own output rows and slot of `scratch` (`SCRATCH`
/// elements), and calls `process` on each run of tiles in turn.
pub(super) fn for_each_run<T: Send, E: Send>(
    g: RunGeometry,
    out: &mut [T],
    scratch: &mut [E],
    process: impl Fn(Tiles, &mut [E], Target<T>) + Sync,
) {
    let (th, tw) = g.tile;
    let height = g.ol.h - g.first_row;
    let (tile_rows, tile_cols) = (height.div_ceil(th), g.ol.w.div_ceil(tw));
    let row_len = g.ol.w * g.ol.stride;
    // As few runs as the slot allows, of even lengths, in whole register tiles of pixels where the
    // slot holds them (a short last run would waste most of its tiles).
    let balanced = tile_cols.div_ceil(tile_cols.div_ceil(g.fit));
    let tiles_per_run = match balanced.next_multiple_of(g.mr) {
        whole if whole <= g.fit => whole,
        _ => balanced,
    };
    // Task `i` takes tile rows `i·n/TASKS..(i + 1)·n/TASKS`: even shares for two or four threads,
    // where chunks of `⌈n/TASKS⌉` rows left one of two threads 8 of the 1/8-resolution 3×3's 14.
    let share = |task: usize| task * tile_rows / TASKS;
    let mut rest = &mut out[..height * row_len];
    let tasks: [_; TASKS] = std::array::from_fn(|task| {
        let (first, end) = (share(task), share(task + 1));
        let rows = (end * th).min(height) - (first * th).min(height);
        let (mine, later) = std::mem::take(&mut rest).split_at_mut(rows * row_len);
        rest = later;
        (first..end, mine)
    });
    tasks
        .into_par_iter()
        .zip(scratch[..SCRATCH].par_chunks_mut(SLOT))
        .for_each(|((task_rows, out_rows), slot)| {
            let first = task_rows.start;
            for ty in task_rows {
                for tx in (0..tile_cols).step_by(tiles_per_run) {
                    let tiles = Tiles {
                        y: g.first_row + ty * th,
                        tx,
                        count: tiles_per_run.min(tile_cols - tx),
                    };
                    let target = Target {
                        out: &mut *out_rows,
                        origin: g.first_row + first * th,
                    };
                    process(tiles, slot, target);
                }
            }
        });
}

/// `count` consecutive tiles of the tile row whose first output row is `y`, from tile column `tx`.
#[derive(Clone, Copy)]
pub(super) struct Tiles {
    pub y: usize,
    pub tx: usize,
    pub count: usize,
}

/// Where a run's outputs go: the output rows a task owns, the first of them output row `origin`.
pub(super) struct Target<'a, T> {
    pub out: &'a mut [T],
    pub origin: usize,
}

/// One run of tiles with the transforms compiled for the ISA (`IsaToken::vectorised`); the
/// products run the ISA's tiles.
fn process<T: ConvElement, S: Scheme<f32, P, O>, const P: usize, const O: usize>(
    job: &Job<T>,
    tiles: Tiles,
    slot: &mut [f32],
    target: Target<T>,
) {
    job.isa.vectorised(
        #[inline(always)]
        |halves| process_generic::<T, S, P, O>(job, tiles, slot, target, halves),
    )
}

#[inline(always)]
fn process_generic<T: ConvElement, S: Scheme<f32, P, O>, const P: usize, const O: usize>(
    job: &Job<T>,
    tiles: Tiles,
    slot: &mut [f32],
    target: Target<T>,
    halves: Halves,
) {
    let w = job.w;
    let (v, m) = slot.split_at_mut(P * tiles.count * w.cin);
    transform_input::<T, S, P, O>(job, tiles, v, halves);
    for (xi, product) in w.products.iter().enumerate() {
        let at = |c: usize| xi * tiles.count * c..(xi + 1) * tiles.count * c;
        conv_row(
            job.isa,
            product.weights(),
            &v[at(w.cin)],
            Layout::dense(1, tiles.count, w.cin),
            &mut m[at(w.cout)],
            Layout::dense(1, tiles.count, w.cout),
            0,
            false,
        );
    }
    transform_output::<T, S, P, O>(job, &m[..P * tiles.count * w.cout], tiles, target, halves);
}

/// Where each position of tile `tile` of the run's input patch is in view `il`: none outside the
/// image (the padding).
#[inline(always)]
pub(super) fn patch_pixels<S: Geometry<P, O>, const P: usize, const O: usize>(
    tiles: Tiles,
    tile: usize,
    il: Layout,
) -> [Option<usize>; P] {
    let y0 = tiles.y as isize - S::PAD.0 as isize;
    let x0 = ((tiles.tx + tile) * S::TILE.1) as isize - S::PAD.1 as isize;
    std::array::from_fn(|k| {
        let (y, x) = (
            y0 + (k / S::PATCH.1) as isize,
            x0 + (k % S::PATCH.1) as isize,
        );
        let inside = (0..il.h as isize).contains(&y) && (0..il.w as isize).contains(&x);
        inside.then(|| il.at(y as usize, x as usize))
    })
}

/// Where each output of tile `tile` of the run goes in rows of `ol` that start at output row
/// `origin`: none past the output's edge.
#[inline(always)]
pub(super) fn output_pixels<S: Geometry<P, O>, const P: usize, const O: usize>(
    tiles: Tiles,
    tile: usize,
    ol: Layout,
    origin: usize,
) -> [Option<usize>; O] {
    let (y0, x0) = (tiles.y, (tiles.tx + tile) * S::TILE.1);
    std::array::from_fn(|i| {
        let (oy, ox) = (y0 + i / S::TILE.1, x0 + i % S::TILE.1);
        (oy < ol.h && ox < ol.w).then(|| ol.at(oy - origin, ox))
    })
}

/// Channels transformed together: one 512-bit vector of f32.
const LANES: usize = 16;

/// Channel chunks `(start, len)` covering `0..c`: whole vectors, then single channels.
fn chunks(c: usize) -> impl Iterator<Item = (usize, usize)> {
    let whole = c / LANES * LANES;
    (0..whole)
        .step_by(LANES)
        .map(|s| (s, LANES))
        .chain((whole..c).map(|s| (s, 1)))
}

/// `V` of every tile of the run into `v` (`[ξ][tile][channel]`). Input outside the image is zero
/// (the padding).
#[inline(always)]
fn transform_input<T: ConvElement, S: Scheme<f32, P, O>, const P: usize, const O: usize>(
    job: &Job<T>,
    tiles: Tiles,
    v: &mut [f32],
    halves: Halves,
) {
    let il = job.il;
    for tile in 0..tiles.count {
        let pixel = patch_pixels::<S, P, O>(tiles, tile, il);
        let at = |xi: usize| (xi * tiles.count + tile) * il.c;
        for (start, n) in chunks(il.c) {
            if n == LANES {
                input_chunk::<T, S, P, O, LANES>(job, &pixel, start, v, at, halves);
            } else {
                input_chunk::<T, S, P, O, 1>(job, &pixel, start, v, at, halves);
            }
        }
    }
}

#[inline(always)]
fn input_chunk<
    T: ConvElement,
    S: Scheme<f32, P, O>,
    const P: usize,
    const O: usize,
    const N: usize,
>(
    job: &Job<T>,
    pixel: &[Option<usize>; P],
    start: usize,
    v: &mut [f32],
    at: impl Fn(usize) -> usize,
    halves: Halves,
) {
    let mut d = [[0f32; N]; P];
    for (row, px) in d.iter_mut().zip(pixel) {
        if let Some(px) = px {
            T::decode_slice(&job.input[px + start..][..N], job.il.q, row, halves);
        }
    }
    for (xi, row) in S::input(&d).iter().enumerate() {
        let dst: &mut [f32; N] = (&mut v[at(xi) + start..][..N])
            .try_into()
            .expect("N values");
        *dst = *row;
    }
}

/// `Y` plus the bias (and ReLU) of every tile of the run, written to the output rows the task owns.
#[inline(always)]
fn transform_output<T: ConvElement, S: Scheme<f32, P, O>, const P: usize, const O: usize>(
    job: &Job<T>,
    m: &[f32],
    tiles: Tiles,
    mut target: Target<T>,
    halves: Halves,
) {
    let c = job.w.cout;
    for tile in 0..tiles.count {
        let pixel = output_pixels::<S, P, O>(tiles, tile, job.ol, target.origin);
        let at = |xi: usize| (xi * tiles.count + tile) * c;
        for (start, n) in chunks(c) {
            if n == LANES {
                output_chunk::<T, S, P, O, LANES>(job, m, &pixel, start, at, &mut target, halves);
            } else {
                output_chunk::<T, S, P, O, 1>(job, m, &pixel, start, at, &mut target, halves);
            }
        }
    }
}

#[inline(always)]
fn output_chunk<
    T: ConvElement,
    S: Scheme<f32, P, O>,
    const P: usize,
    const O: usize,
    const N: usize,
>(
    job: &Job<T>,
    m: &[f32],
    pixel: &[Option<usize>; O],
    start: usize,
    at: impl Fn(usize) -> usize,
    target: &mut Target<T>,
    halves: Halves,
) {
    let mut products = [[0f32; N]; P];
    for (xi, row) in products.iter_mut().enumerate() {
        row.copy_from_slice(&m[at(xi) + start..][..N]);
    }
    let bias: &[f32; N] = job.w.bias[start..][..N].try_into().expect("N values");
    for (values, px) in S::output(&products).iter().zip(pixel) {
        if let Some(px) = px {
            let dst = &mut target.out[px + start..][..N];
            let mut y = [0f32; N];
            for l in 0..N {
                y[l] = values[l] + bias[l];
            }
            if job.relu {
                for v in &mut y {
                    *v = v.max(0.0);
                }
            }
            T::encode_slice(&y, job.ol.q, dst, halves);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kernels::conv::conv2d;
    use crate::kernels::noise;

    /// Against the direct convolution on every ISA this CPU has, for each algorithm: odd and even
    /// sizes (tiles cut by the border), more tile columns than one run holds, channel ranges of wider
    /// tensors on both sides, channel counts that are not whole vectors, with and without ReLU.
    #[test]
    fn matches_the_direct_convolution() {
        let cases = [
            ((3, 3), (1, 1, 3, 16), true),
            ((3, 3), (5, 7, 16, 32), false),
            ((3, 3), (8, 9, 40, 48), true),
            ((3, 3), (6, 300, 64, 64), false),
            ((3, 3), (3, 40, 256, 128), true),
            ((1, 5), (3, 7, 24, 32), false),
            ((1, 5), (4, 150, 384, 128), false),
            ((5, 1), (7, 3, 24, 40), true),
            ((5, 1), (9, 130, 384, 128), false),
        ];
        for (seed, &((kh, kw), (h, w, cin, cout), relu)) in cases.iter().enumerate() {
            let shape = ConvShape::new(cout, cin, kh, kw, 1, kh / 2, kw / 2);
            let seed = seed as u64;
            let weight = noise(seed, cout * cin * kh * kw);
            let bias = noise(seed + 100, cout);
            let conv = PackedConv::<f32>::pack(shape, &weight, Some(&bias));
            // Input: channels 2.. of a tensor with 2 more; output: channels 1.. of one with 3 more.
            let il = Layout {
                offset: 2,
                stride: cin + 2,
                ..Layout::dense(h, w, cin)
            };
            let ol = Layout {
                offset: 1,
                stride: cout + 3,
                ..Layout::dense(h, w, cout)
            };
            let input = noise(seed + 200, il.span());
            check_against_direct(&conv, &input, il, ol, relu);
        }
    }

    /// The concatenation of two transformed convolutions (the GRU's z and r gates) is the
    /// concatenation of their outputs.
    #[test]
    fn concatenated_outputs_match_the_direct_convolution() {
        let shape = ConvShape::new(32, 24, 1, 5, 1, 0, 2);
        let (a, b) = [1, 2]
            .map(|s| {
                PackedConv::<f32>::pack(shape, &noise(s, 32 * 24 * 5), Some(&noise(s + 9, 32)))
            })
            .into();
        let both = PackedConv::concat_outputs(&a, &b);
        assert!(both.weights().winograd.is_some());
        let il = Layout::dense(5, 11, 24);
        check_against_direct(
            &both,
            &noise(3, il.span()),
            il,
            Layout::dense(5, 11, 64),
            true,
        );
    }

    fn check_against_direct(
        conv: &PackedConv<f32>,
        input: &[f32],
        il: Layout,
        ol: Layout,
        relu: bool,
    ) {
        let wino = conv.weights().winograd.expect("a Winograd form");
        let s = conv.shape;
        for isa in IsaToken::available() {
            let mut direct = vec![7.0f32; ol.span()];
            conv2d(isa, conv.weights(), input, il, &mut direct, ol, relu);
            let mut fast = vec![-3.0f32; ol.span()];
            let mut scratch = vec![0f32; SCRATCH];
            winograd_conv2d(
                isa,
                wino,
                input,
                il,
                &mut fast,
                ol,
                0..ol.h,
                relu,
                &mut scratch,
            );
            let scale = direct.iter().fold(1f32, |m, v| m.max(v.abs()));
            for (i, (a, b)) in fast.iter().zip(&direct).enumerate() {
                let in_view = (i % ol.stride).wrapping_sub(ol.offset) < ol.c;
                let expected = if in_view { *b } else { -3.0 };
                assert!(
                    (a - expected).abs() <= 1e-5 * scale,
                    "{isa:?} {s:?} {}x{}: element {i}: {a} against {expected}",
                    il.h,
                    il.w
                );
            }
        }
    }

    #[test]
    fn only_float_stride_1_convolutions_of_the_algorithms_shapes_have_one() {
        let form = |shape: ConvShape| {
            let n = shape.cout * shape.cin * shape.taps();
            PackedConv::<f32>::pack(shape, &vec![0.5; n], None)
                .weights()
                .winograd
                .is_some()
        };
        assert!(form(ConvShape::new(32, 8, 3, 3, 1, 1, 1)));
        assert!(!form(ConvShape::new(32, 8, 3, 3, 2, 1, 1)));
        assert!(form(ConvShape::new(32, 8, 1, 5, 1, 0, 2)));
        assert!(form(ConvShape::new(32, 8, 5, 1, 1, 2, 0)));
        assert!(!form(ConvShape::new(32, 8, 1, 5, 1, 2, 0)));
        assert!(!form(ConvShape::new(32, 8, 5, 5, 1, 2, 2)));
        assert!(!form(ConvShape::new(32, 8, 1, 1, 1, 0, 0)));
        assert!(!form(ConvShape::new(32, 8, 3, 3, 1, 0, 0)));
        assert!(!form(ConvShape::new(2, 8, 3, 3, 1, 1, 1)));
    }

    /// f16 tensors run the same f32 transforms and products: the result is the f32 convolution of
    /// the same values, rounded once to half.
    #[test]
    fn f16_matches_the_f32_convolution_to_half_precision() {
        use half::f16;
        for (seed, (kh, kw)) in [(3, 3), (1, 5), (5, 1)].into_iter().enumerate() {
            let shape = ConvShape::new(48, 40, kh, kw, 1, kh / 2, kw / 2);
            let weight = noise(seed as u64, 48 * 40 * kh * kw);
            let (il, ol) = (Layout::dense(7, 9, 40), Layout::dense(7, 9, 48));
            let values: Vec<f32> = noise(seed as u64 + 50, il.span())
                .into_iter()
                .map(|v| f16::from_f32(v).to_f32())
                .collect();
            let halves: Vec<f16> = values.iter().map(|&v| f16::from_f32(v)).collect();
            let reference = PackedConv::<f32>::pack(shape, &weight, None);
            let conv = PackedConv::<f16>::pack(shape, &weight, None);
            let wino = conv.weights().winograd.expect("f16 has a Winograd form");
            for isa in IsaToken::available() {
                let mut expected = vec![0f32; ol.span()];
                conv2d(
                    isa,
                    reference.weights(),
                    &values,
                    il,
                    &mut expected,
                    ol,
                    false,
                );
                let mut out = vec![f16::ZERO; ol.span()];
                let mut scratch = vec![0f32; SCRATCH];
                winograd_conv2d(
                    isa,
                    wino,
                    &halves,
                    il,
                    &mut out,
                    ol,
                    0..ol.h,
                    false,
                    &mut scratch,
                );
                let scale = expected.iter().fold(1f32, |m, v| m.max(v.abs()));
                for (a, b) in out.iter().zip(&expected) {
                    assert!(
                        (a.to_f32() - b).abs() <= 1e-3 * scale,
                        "{isa:?} {kh}x{kw}: {a} against {b}"
                    );
                }
            }
        }
    }
}

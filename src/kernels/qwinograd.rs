//! Winograd minimal filtering for the int8 profile's stride-1 3×3, 1×5 and 5×1 convolutions, in
//! exact integer arithmetic, for CPUs without VNNI: F(4×4, 3×3) makes 36 products per 16 outputs and
//! input channel instead of 144, F(3×3, 3×3) 25 per 9 instead of 81, F(3, 5) 7 per 3 instead of 15.
//!
//! Each algorithm is a Toom–Cook table in integers (`Toom`): `Bᵀ` and `G` (the powers of each point)
//! are integer matrices, and `Aᵀ` carries every fraction times a common `scale`. The input codes less
//! their zero points (so that the padding is real zero) are transformed in i32 and fit i16, and so do
//! the transformed kernels, so each product is one lane of `vpmaddwd` over a pair of input channels.
//! Every sum is i32 modulo 2³², where the transforms are identities: `Aᵀ M A` is `scale` (`scale²`
//! in 2-D) times the direct convolution's sum, which is small enough (checked when the weights are
//! packed) to be recovered exactly from that modulo 2³² (`Divider`). The requantized output is then
//! the direct convolution's, bit for bit, whatever the tiling. With VNNI the direct tile (`vpdpbusd`,
//! 4 products per lane) makes more products per instruction than the transform saves, so only AVX2
//! runs this (`ConvElement::runs_transformed`).

use super::isa::{Isa, IsaToken};
use super::layout::Layout;
use super::requant::{store_codes, Requant};
use super::shape::{ConvShape, NR};
use super::winograd::{
    for_each_run, output_pixels, patch_pixels, separable, times, transform_3x3, RunGeometry,
    Scheme, Target, Tiles, SLOT,
};
use std::num::Wrapping;
use std::ops::Range;

/// Elements of scratch `qwinograd_conv2d` needs (as i32).
pub const SCRATCH: usize = super::winograd::SCRATCH;

/// The ring the transforms run in.
type Z = Wrapping<i32>;

/// Output channels per product tile, and the rows (tiles) of one: 12 accumulators, two weight vectors
/// and a broadcast input pair in AVX2's 16 registers.
const LANES: usize = 16;
const PRODUCT_ROWS: usize = 6;

/// F(m, r) on `A = m + r − 1` points in integers: `Aᵀ[(G g) ⊙ (Bᵀ d)] = scale · (g ⋆ d)`.
struct Toom<const A: usize, const M: usize, const R: usize> {
    bt: [[i32; A]; A],
    g: [[i32; R]; A],
    at: [[i32; A]; M],
    scale: i32,
}

/// The largest row sum of |entries|: what a matrix multiplies the largest input by.
const fn gain<const K: usize, const N: usize>(m: &[[i32; K]; N]) -> i64 {
    let (mut best, mut i) = (0, 0);
    while i < N {
        let (mut sum, mut k) = (0, 0);
        while k < K {
            sum += m[i][k].unsigned_abs() as i64;
            k += 1;
        }
        if sum > best {
            best = sum;
        }
        i += 1;
    }
    best
}

/// F(3, 3) on the points 0, ±1, 2, ∞.
const F3K3: Toom<5, 3, 3> = Toom {
    bt: [
        [2, -1, -2, 1, 0],
        [0, -2, -1, 1, 0],
        [0, 2, -3, 1, 0],
        [0, -1, 0, 1, 0],
        [0, 2, -1, -2, 1],
    ],
    g: [[1, 0, 0], [1, 1, 1], [1, -1, 1], [1, 2, 4], [0, 0, 1]],
    at: [[3, -3, -1, 1, 0], [0, -3, 1, 2, 0], [0, -3, -1, 4, 6]],
    scale: 6,
};

/// F(4, 3) on the points 0, ±1, ±2, ∞.
const F4K3: Toom<6, 4, 3> = Toom {
    bt: [
        [4, 0, -5, 0, 1, 0],
        [0, -4, -4, 1, 1, 0],
        [0, 4, -4, -1, 1, 0],
        [0, -2, -1, 2, 1, 0],
        [0, 2, -1, -2, 1, 0],
        [0, 4, 0, -5, 0, 1],
    ],
    g: [
        [1, 0, 0],
        [1, 1, 1],
        [1, -1, 1],
        [1, 2, 4],
        [1, -2, 4],
        [0, 0, 1],
    ],
    at: [
        [6, -4, -4, 1, 1, 0],
        [0, -4, 4, 2, -2, 0],
        [0, -4, -4, 4, 4, 0],
        [0, -4, 4, 8, -8, 24],
    ],
    scale: 24,
};

/// F(3, 5) on the points 0, ±1, ±2, ½, ∞ (½'s powers times 16).
const F3K5: Toom<7, 3, 5> = Toom {
    bt: [
        [-4, 8, 5, -10, -1, 2, 0],
        [0, 4, -4, -9, 1, 2, 0],
        [0, -4, 12, -7, -3, 2, 0],
        [0, 2, -3, -4, 3, 2, 0],
        [0, -2, 5, 0, -5, 2, 0],
        [0, 4, 0, -5, 0, 1, 0],
        [0, -4, 8, 5, -10, -1, 2],
    ],
    g: [
        [1, 0, 0, 0, 0],
        [1, 1, 1, 1, 1],
        [1, -1, 1, -1, 1],
        [1, 2, 4, 8, 16],
        [1, -2, 4, -8, 16],
        [16, 8, 4, 2, 1],
        [0, 0, 0, 0, 1],
    ],
    at: [
        [-90, -60, 20, 5, -3, 16, 0],
        [0, -60, -20, 10, 6, 8, 0],
        [0, -60, 20, 20, -12, 4, 180],
    ],
    scale: 360,
};

/// `m x` in the ring.
#[inline(always)]
fn apply<const I: usize, const O: usize>(m: &[[i32; I]; O], x: [Z; I]) -> [Z; O] {
    std::array::from_fn(|i| (0..I).fold(Z::default(), |sum, k| sum + Wrapping(m[i][k]) * x[k]))
}

/// Exact division by `scale = 2^shift · odd` of a multiple `y = scale · q` known modulo 2³², for
/// |q| < 2^(31 − shift): `y >> shift` is `odd · q` modulo 2^(32 − shift), the odd part's inverse
/// modulo 2³² takes it to `q` there, and the shift back sign-extends it.
#[derive(Clone, Copy)]
struct Divider {
    shift: u32,
    inverse: u32,
}

impl Divider {
    const fn new(scale: i32) -> Divider {
        let shift = scale.trailing_zeros();
        let odd = (scale >> shift) as u32;
        // Newton's iteration doubles the correct low bits: 3 (odd² ≡ 1 mod 8), 6, 12, 24, 48.
        let mut inverse = odd;
        let mut i = 0;
        while i < 4 {
            inverse = inverse.wrapping_mul(2u32.wrapping_sub(odd.wrapping_mul(inverse)));
            i += 1;
        }
        Divider { shift, inverse }
    }

    #[inline(always)]
    fn quotient(self, y: i32) -> i32 {
        (((y as u32 >> self.shift).wrapping_mul(self.inverse) << self.shift) as i32) >> self.shift
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Algorithm {
    /// F(4×4, 3×3): 3×3 kernel, padding 1, few input channels.
    F4x4K3x3,
    /// F(3×3, 3×3): 3×3 kernel, padding 1.
    F3x3K3x3,
    /// F(3, 5) along rows: 1×5 kernel, padding (0, 2).
    F3K1x5,
    /// F(3, 5) along columns: 5×1 kernel, padding (2, 0).
    F3K5x1,
}

/// An exact scheme: its kernel transform, the factor its outputs carry, and the largest transformed
/// input (from codes less zero points, |d| ≤ 255) and kernel (from |g| ≤ 127) it makes.
trait Exact<const P: usize, const O: usize>: Scheme<Z, P, O> {
    const SCALE: i32;
    const V_BOUND: i64;
    const U_BOUND: i64;
    const DIVIDER: Divider = Divider::new(Self::SCALE);
    fn kernel(g: &[i32]) -> Vec<i32>;

    /// Whether the scheme is exact for `s` and a run of its tiles fits a slot: its largest sum
    /// within the `Divider`'s range (the transformed values fit i16 and their pair sums i32 for
    /// every shape, checked when compiled).
    fn fits(s: &ConvShape) -> bool {
        const {
            let i16_max = i16::MAX as i64;
            assert!(Self::V_BOUND <= i16_max && Self::U_BOUND <= i16_max);
            assert!(2 * Self::V_BOUND * Self::U_BOUND <= i32::MAX as i64);
        };
        let largest = (s.cin * s.taps()) as i64 * 255 * 127;
        let slot = P * (s.cin / 2 + s.cout.next_multiple_of(LANES));
        largest < 1 << (31 - Self::SCALE.trailing_zeros()) && slot <= SLOT
    }
}

/// F(m×m, 3×3) from the 1-D table: both transforms applied along columns and then rows.
struct Square<const A: usize, const M: usize>;

macro_rules! square {
    ($toom:ident, $a:literal, $m:literal) => {
        impl Scheme<Z, { $a * $a }, { $m * $m }> for Square<$a, $m> {
            const TILE: (usize, usize) = ($m, $m);
            const PATCH: (usize, usize) = ($a, $a);
            const PAD: (usize, usize) = (1, 1);

            #[inline(always)]
            fn input<const N: usize>(d: &[[Z; N]; $a * $a]) -> [[Z; N]; $a * $a] {
                separable(d, |x| apply(&$toom.bt, x))
            }

            #[inline(always)]
            fn output<const N: usize>(m: &[[Z; N]; $a * $a]) -> [[Z; N]; $m * $m] {
                separable(m, |x| apply(&$toom.at, x))
            }
        }

        impl Exact<{ $a * $a }, { $m * $m }> for Square<$a, $m> {
            const SCALE: i32 = $toom.scale * $toom.scale;
            const V_BOUND: i64 = 255 * gain(&$toom.bt).pow(2);
            const U_BOUND: i64 = 127 * gain(&$toom.g).pow(2);
            fn kernel(g: &[i32]) -> Vec<i32> {
                transform_3x3(std::array::from_fn(|i| g[i]), &$toom.g)
            }
        }
    };
}
square!(F3K3, 5, 3);
square!(F4K3, 6, 4);

/// F(3, 5) along rows (1×5 kernel) or, `ALONG_COLUMNS`, along columns (5×1).
struct F3K5Line<const ALONG_COLUMNS: bool>;

impl<const ALONG_COLUMNS: bool> Scheme<Z, 7, 3> for F3K5Line<ALONG_COLUMNS> {
    const TILE: (usize, usize) = if ALONG_COLUMNS { (3, 1) } else { (1, 3) };
    const PATCH: (usize, usize) = if ALONG_COLUMNS { (7, 1) } else { (1, 7) };
    const PAD: (usize, usize) = if ALONG_COLUMNS { (2, 0) } else { (0, 2) };

    #[inline(always)]
    fn input<const N: usize>(d: &[[Z; N]; 7]) -> [[Z; N]; 7] {
        lanes_apply(&F3K5.bt, d)
    }

    #[inline(always)]
    fn output<const N: usize>(m: &[[Z; N]; 7]) -> [[Z; N]; 3] {
        lanes_apply(&F3K5.at, m)
    }
}

impl<const ALONG_COLUMNS: bool> Exact<7, 3> for F3K5Line<ALONG_COLUMNS> {
    const SCALE: i32 = F3K5.scale;
    const V_BOUND: i64 = 255 * gain(&F3K5.bt);
    const U_BOUND: i64 = 127 * gain(&F3K5.g);
    fn kernel(g: &[i32]) -> Vec<i32> {
        times(&F3K5.g, std::array::from_fn(|k| g[k])).to_vec()
    }
}

/// `apply` to each of the `N` channels of a 1-D patch.
#[inline(always)]
fn lanes_apply<const N: usize, const I: usize, const O: usize>(
    m: &[[i32; I]; O],
    x: &[[Z; N]; I],
) -> [[Z; N]; O] {
    let mut y = [[Z::default(); N]; O];
    for l in 0..N {
        for (o, v) in apply(m, std::array::from_fn(|k| x[k][l]))
            .into_iter()
            .enumerate()
        {
            y[o][l] = v;
        }
    }
    y
}

/// Two i16 values in one i32, `lo` in the low half: the operand order of `vpmaddwd`.
fn pair(lo: i32, hi: i32) -> i32 {
    debug_assert!(i16::try_from(lo).is_ok() && i16::try_from(hi).is_ok());
    (u32::from(lo as u16) | (hi as u32) << 16) as i32
}

/// The two i16 halves of a pair, sign-extended.
fn halves(p: i32) -> (i32, i32) {
    (i32::from(p as i16), p >> 16)
}

/// The transformed kernels of one int8 convolution. Its bias and requantization stay the direct
/// convolution's (`Int8Stage`), so changing those (`scale_output_pow2`) changes both forms.
#[derive(Clone, Debug)]
pub struct QWinograd {
    algorithm: Algorithm,
    cin: usize,
    cout: usize,
    /// `U_ξ` of each position ξ as `[ξ][cout / LANES][cin/2][LANES]` (`cout` rounded up), each
    /// element the pair of input channels `2k`, `2k + 1`: a product tile's weights are contiguous,
    /// where rows of all outputs would map to few L1 sets (a stride of 1 KiB for 256 outputs).
    u: Vec<i32>,
    /// The input's zero point per channel.
    zeros: Vec<i32>,
}

impl QWinograd {
    /// The exact transformed form of an int8 convolution of `shape` (weights `wq` in PyTorch order,
    /// `input_zeros` per input channel), when it has one: the algorithms' shapes, stride 1, at least
    /// 16 outputs, and the first algorithm of the shape that `Exact::fits` (fewest products first).
    pub fn new(shape: &ConvShape, wq: &[i8], input_zeros: &[i32]) -> Option<QWinograd> {
        let s = shape;
        if s.stride != 1 || s.cout < 16 || !s.cin.is_multiple_of(2) {
            return None;
        }
        type Kernel = fn(&[i32]) -> Vec<i32>;
        let (algorithm, positions, kernel): (_, usize, Kernel) =
            match (s.kh, s.kw, s.pad_h, s.pad_w) {
                (3, 3, 1, 1) if Square::<6, 4>::fits(s) => {
                    (Algorithm::F4x4K3x3, 36, Square::<6, 4>::kernel)
                }
                (3, 3, 1, 1) if Square::<5, 3>::fits(s) => {
                    (Algorithm::F3x3K3x3, 25, Square::<5, 3>::kernel)
                }
                (1, 5, 0, 2) if F3K5Line::<false>::fits(s) => {
                    (Algorithm::F3K1x5, 7, F3K5Line::<false>::kernel)
                }
                (5, 1, 2, 0) if F3K5Line::<true>::fits(s) => {
                    (Algorithm::F3K5x1, 7, F3K5Line::<true>::kernel)
                }
                _ => return None,
            };
        let (kp, cp) = (s.cin / 2, s.cout.next_multiple_of(LANES));
        let mut u = vec![0i32; positions * kp * cp];
        for (oi, filter) in wq.chunks_exact(s.cin * s.taps()).enumerate() {
            for (ii, g) in filter.chunks_exact(s.taps()).enumerate() {
                let g: Vec<i32> = g.iter().map(|&v| i32::from(v)).collect();
                for (xi, v) in kernel(&g).into_iter().enumerate() {
                    let panel = xi * cp + oi / LANES * LANES;
                    let at = &mut u[(panel * kp) + ii / 2 * LANES + oi % LANES];
                    let (lo, hi) = halves(*at);
                    *at = if ii % 2 == 0 {
                        pair(v, hi)
                    } else {
                        pair(lo, v)
                    };
                }
            }
        }
        Some(QWinograd {
            algorithm,
            cin: s.cin,
            cout: s.cout,
            u,
            zeros: input_zeros.to_vec(),
        })
    }

    /// `a`'s outputs followed by `b`'s (see `PackedConv::concat_outputs`), when both are the same
    /// algorithm on the same input and `a`'s outputs fill its product tiles.
    pub fn concat(a: &QWinograd, b: &QWinograd) -> Option<QWinograd> {
        let same = a.algorithm == b.algorithm && a.cin == b.cin && a.zeros == b.zeros;
        (same && a.cout.is_multiple_of(LANES)).then(|| {
            let position = |w: &QWinograd| w.cin / 2 * w.padded_cout();
            QWinograd {
                cout: a.cout + b.cout,
                u: a.u
                    .chunks_exact(position(a))
                    .zip(b.u.chunks_exact(position(b)))
                    .flat_map(|(x, y)| x.iter().chain(y).copied())
                    .collect(),
                ..a.clone()
            }
        })
    }

    fn padded_cout(&self) -> usize {
        self.cout.next_multiple_of(LANES)
    }
}

/// A transformed int8 convolution with the direct one's bias (`cout` values, before the zero-point
/// correction, which the transform makes unnecessary) and output stage (one `Requant` per `NR`
/// outputs).
#[derive(Clone, Copy)]
pub struct QConv<'a> {
    pub w: &'a QWinograd,
    pub bias: &'a [i32],
    pub requant: &'a [Requant],
}

/// `out = requant(conv(input))` of output rows `rows` only, exactly as the direct int8 convolution
/// computes it (same contract as `conv2d_rows`; the tiles start at `rows.start`, which the exact
/// arithmetic makes as good as any other start); `scratch` holds at least `SCRATCH` elements.
#[allow(clippy::too_many_arguments)]
pub fn qwinograd_conv2d(
    isa: IsaToken,
    conv: QConv,
    input: &[u8],
    il: Layout,
    out: &mut [u8],
    ol: Layout,
    rows: Range<usize>,
    relu: bool,
    scratch: &mut [i32],
) {
    let w = conv.w;
    assert_eq!((il.c, ol.c), (w.cin, w.cout), "channels");
    assert_eq!(
        (il.h, il.w),
        (ol.h, ol.w),
        "a stride-1 convolution padded to keep the size"
    );
    assert!(rows.start <= rows.end && rows.end <= ol.h, "output rows");
    assert!(conv.bias.len() >= w.cout && conv.requant.len() >= w.cout.div_ceil(NR));
    assert!(w.zeros.len() >= w.cin, "input zero points");
    let band = rows.len() * ol.w * ol.stride;
    assert!(input.len() >= il.span() && out.len() >= band && scratch.len() >= SCRATCH);
    let job = Job {
        isa,
        conv,
        input,
        il,
        ol: ol.with_rows(rows.end),
        relu,
    };
    let first = rows.start;
    match w.algorithm {
        Algorithm::F4x4K3x3 => run::<Square<6, 4>, 36, 16>(&job, first, out, scratch),
        Algorithm::F3x3K3x3 => run::<Square<5, 3>, 25, 9>(&job, first, out, scratch),
        Algorithm::F3K1x5 => run::<F3K5Line<false>, 7, 3>(&job, first, out, scratch),
        Algorithm::F3K5x1 => run::<F3K5Line<true>, 7, 3>(&job, first, out, scratch),
    }
}

struct Job<'a> {
    isa: IsaToken,
    conv: QConv<'a>,
    input: &'a [u8],
    il: Layout,
    ol: Layout,
    relu: bool,
}

fn run<S: Exact<P, O>, const P: usize, const O: usize>(
    job: &Job,
    first_row: usize,
    out: &mut [u8],
    scratch: &mut [i32],
) {
    let w = job.conv.w;
    let geometry = RunGeometry {
        tile: S::TILE,
        ol: job.ol,
        first_row,
        fit: SLOT / (P * (w.cin / 2 + w.padded_cout())),
        mr: PRODUCT_ROWS,
    };
    for_each_run(geometry, out, scratch, |tiles, slot, target| {
        job.isa.vectorised(
            #[inline(always)]
            || process::<S, P, O>(job, tiles, slot, target),
        )
    });
}

/// One run of tiles: `V` of each tile, the products `M_ξ = V_ξ · U_ξ` of each position, `Y`.
#[inline(always)]
fn process<S: Exact<P, O>, const P: usize, const O: usize>(
    job: &Job,
    tiles: Tiles,
    slot: &mut [i32],
    target: Target<u8>,
) {
    let w = job.conv.w;
    let (kp, cp, n) = (w.cin / 2, w.padded_cout(), tiles.count);
    let (v, m) = slot.split_at_mut(P * n * kp);
    transform_input::<S, P, O>(job, tiles, v);
    for xi in 0..P {
        PairProducts {
            v: &v[xi * n * kp..][..n * kp],
            u: &w.u[xi * kp * cp..][..kp * cp],
            m: &mut m[xi * n * cp..][..n * cp],
            tiles: n,
            kp,
            cp,
        }
        .run(job.isa);
    }
    transform_output::<S, P, O>(job, &m[..P * n * cp], tiles, target);
}

/// `V` of every tile of the run into `v` (`[ξ][tile][channel pair]`).
#[inline(always)]
fn transform_input<S: Exact<P, O>, const P: usize, const O: usize>(
    job: &Job,
    tiles: Tiles,
    v: &mut [i32],
) {
    let cin = job.il.c;
    let whole = cin / LANES * LANES;
    for tile in 0..tiles.count {
        let pixel = patch_pixels::<Z, S, P, O>(tiles, tile, job.il);
        let at = |xi: usize| (xi * tiles.count + tile) * cin / 2;
        for start in (0..whole).step_by(LANES) {
            input_chunk::<S, P, O, LANES>(job, &pixel, start, v, at);
        }
        // Int8 convolutions have channels in fours.
        for start in (whole..cin).step_by(4) {
            input_chunk::<S, P, O, 4>(job, &pixel, start, v, at);
        }
    }
}

#[inline(always)]
fn input_chunk<S: Exact<P, O>, const P: usize, const O: usize, const N: usize>(
    job: &Job,
    pixel: &[Option<usize>; P],
    start: usize,
    v: &mut [i32],
    at: impl Fn(usize) -> usize,
) {
    let zeros: &[i32; N] = job.conv.w.zeros[start..][..N].try_into().expect("N values");
    let mut d = [[Z::default(); N]; P];
    for (row, px) in d.iter_mut().zip(pixel) {
        if let Some(px) = px {
            let src: &[u8; N] = job.input[px + start..][..N].try_into().expect("N values");
            for l in 0..N {
                row[l] = Wrapping(i32::from(src[l]) - zeros[l]);
            }
        }
    }
    for (xi, row) in S::input(&d).iter().enumerate() {
        let dst = &mut v[at(xi) + start / 2..][..N / 2];
        for (k, p) in dst.iter_mut().enumerate() {
            *p = pair(row[2 * k].0, row[2 * k + 1].0);
        }
    }
}

/// `Y / SCALE` plus the bias, requantized, of every tile of the run, into the rows the task owns.
#[inline(always)]
fn transform_output<S: Exact<P, O>, const P: usize, const O: usize>(
    job: &Job,
    m: &[i32],
    tiles: Tiles,
    mut target: Target<u8>,
) {
    let cp = job.conv.w.padded_cout();
    for tile in 0..tiles.count {
        let pixel = output_pixels::<Z, S, P, O>(tiles, tile, job.ol, target.origin);
        let at = |xi: usize| (xi * tiles.count + tile) * cp;
        for start in (0..cp).step_by(LANES) {
            output_chunk::<S, P, O>(job, m, &pixel, start, at, &mut target);
        }
    }
}

#[inline(always)]
fn output_chunk<S: Exact<P, O>, const P: usize, const O: usize>(
    job: &Job,
    m: &[i32],
    pixel: &[Option<usize>; O],
    start: usize,
    at: impl Fn(usize) -> usize,
    target: &mut Target<u8>,
) {
    let mut products = [[Z::default(); LANES]; P];
    for (xi, row) in products.iter_mut().enumerate() {
        for (p, &v) in row.iter_mut().zip(&m[at(xi) + start..][..LANES]) {
            *p = Wrapping(v);
        }
    }
    // A chunk lies inside one requantization panel (LANES divides NR).
    let (rq, lane) = (&job.conv.requant[start / NR], start % NR);
    let n = LANES.min(job.conv.w.cout - start);
    let mut bias = [0i32; LANES];
    bias[..n].copy_from_slice(&job.conv.bias[start..][..n]);
    for (values, px) in S::output(&products).iter().zip(pixel) {
        if let Some(px) = px {
            let mut acc = [0i32; LANES];
            for l in 0..LANES {
                acc[l] = bias[l].wrapping_add(S::DIVIDER.quotient(values[l].0));
            }
            let dst = &mut target.out[px + start..][..n];
            store_codes(job.isa, &acc, rq, lane, job.relu, dst);
        }
    }
}

/// `m[t·cp + j] = Σ_k lo(v[t·kp + k])·lo(w_kj) + hi(v[t·kp + k])·hi(w_kj)` (wrapping i32; `lo`,
/// `hi` the halves of a `pair`) for every tile `t < tiles` and output `j < cp`, where
/// `w_kj = u[(j / LANES · kp + k) · LANES + j % LANES]`.
struct PairProducts<'a> {
    v: &'a [i32],
    u: &'a [i32],
    m: &'a mut [i32],
    tiles: usize,
    kp: usize,
    cp: usize,
}

impl PairProducts<'_> {
    fn run(&mut self, isa: IsaToken) {
        assert!(
            self.cp.is_multiple_of(LANES),
            "whole product tiles of outputs"
        );
        assert!(
            self.v.len() >= self.tiles * self.kp
                && self.u.len() >= self.kp * self.cp
                && self.m.len() >= self.tiles * self.cp,
            "product operands"
        );
        if self.tiles == 0 {
            return;
        }
        match isa.isa() {
            #[cfg(target_arch = "x86_64")]
            // SAFETY: an `IsaToken` is only made for a family the CPU has (each of them has AVX2),
            // and the lengths checked above bound every pointer the tiles form.
            Isa::Avx2 | Isa::Avx512 | Isa::Vnni => unsafe { x86::pair_products_avx2(self) },
            _ => self.run_scalar(),
        }
    }

    fn run_scalar(&mut self) {
        for (t, row) in self
            .m
            .chunks_exact_mut(self.cp)
            .take(self.tiles)
            .enumerate()
        {
            row.fill(0);
            let v = &self.v[t * self.kp..][..self.kp];
            let panels = self.u.chunks_exact(self.kp * LANES);
            for (outputs, panel) in row.chunks_exact_mut(LANES).zip(panels) {
                for (&a, u) in v.iter().zip(panel.chunks_exact(LANES)) {
                    let (a0, a1) = halves(a);
                    for (acc, &b) in outputs.iter_mut().zip(u) {
                        let (b0, b1) = halves(b);
                        *acc = acc.wrapping_add(a0 * b0 + a1 * b1);
                    }
                }
            }
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use super::{PairProducts, LANES, PRODUCT_ROWS};
    use std::arch::x86_64::*;

    /// SAFETY (caller): the CPU has AVX2, and `PairProducts::run`'s length checks passed.
    #[target_feature(enable = "avx2")]
    pub unsafe fn pair_products_avx2(p: &mut PairProducts) {
        for j in (0..p.cp).step_by(LANES) {
            for t in (0..p.tiles).step_by(PRODUCT_ROWS) {
                // SAFETY: this function's contract; `tile` stays inside tiles `t..` and outputs
                // `j..j + LANES`, which the checked lengths contain.
                unsafe { tile(p, t, j) }
            }
        }
    }

    /// Tiles `t0..t0 + PRODUCT_ROWS` (rows past the last tile repeat it and are not stored) ×
    /// outputs `j0..j0 + 16`: per channel pair, two weight vectors, and one broadcast and two
    /// `vpmaddwd` per row.
    #[target_feature(enable = "avx2")]
    #[inline]
    unsafe fn tile(p: &mut PairProducts, t0: usize, j0: usize) {
        // SAFETY: this function's contract, which its caller keeps: the CPU has AVX2, rows are
        // clamped to the last tile, and `k < kp`, `j0 + 16 ≤ cp` stay inside `v`, `u` and `m`.
        unsafe {
            let rows: [*const i32; PRODUCT_ROWS] =
                std::array::from_fn(|i| p.v.as_ptr().add((t0 + i).min(p.tiles - 1) * p.kp));
            let mut acc = [[_mm256_setzero_si256(); 2]; PRODUCT_ROWS];
            let mut u = p.u.as_ptr().add(j0 * p.kp);
            for k in 0..p.kp {
                let b = [
                    _mm256_loadu_si256(u.cast()),
                    _mm256_loadu_si256(u.add(8).cast()),
                ];
                for (row, a) in acc.iter_mut().zip(&rows) {
                    let a = _mm256_set1_epi32(a.add(k).read());
                    for (r, b) in row.iter_mut().zip(&b) {
                        *r = _mm256_add_epi32(*r, _mm256_madd_epi16(a, *b));
                    }
                }
                u = u.add(LANES);
            }
            for (i, row) in acc.iter().enumerate().take(p.tiles - t0) {
                let out = p.m.as_mut_ptr().add((t0 + i) * p.cp + j0);
                _mm256_storeu_si256(out.cast(), row[0]);
                _mm256_storeu_si256(out.add(8).cast(), row[1]);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kernels::conv::{conv2d, PackedConv};
    use crate::kernels::{noise, Quant};

    /// An int8 convolution from noise: weights over the whole i8 range, per-channel input zero points
    /// (the extremes included), output channels requantized each its own way.
    fn quantized(shape: ConvShape, seed: u64) -> PackedConv<u8> {
        let n = shape.cout * shape.cin * shape.taps();
        let wq: Vec<i8> = noise(seed, n).iter().map(|v| (v * 127.5) as i8).collect();
        let w_scale: Vec<f32> = (0..shape.cout).map(|o| 1e-4 * (1 + o % 7) as f32).collect();
        let bias: Vec<i32> = noise(seed + 1, shape.cout)
            .iter()
            .map(|v| (v * 5e4) as i32)
            .collect();
        let zeros: Vec<i32> = (0..shape.cin)
            .map(|i| [0, 255, 128, (i * 37 % 256) as i32][i % 4])
            .collect();
        let out_q: Vec<Quant> = (0..shape.cout)
            .map(|o| Quant {
                scale: 0.05 + 0.01 * (o % 5) as f32,
                zero: (o * 29 % 256) as i32,
            })
            .collect();
        PackedConv::pack_quantized(shape, &wq, &w_scale, &bias, &zeros, &out_q).expect("packs")
    }

    /// Bit for bit the direct (scalar) convolution, on every ISA this CPU has: each algorithm, odd
    /// and even sizes, more tiles than a run holds, views of wider tensors, outputs that do not fill
    /// a product tile, the GRU's widest reduction, with and without ReLU, whole and in bands.
    #[test]
    fn matches_the_direct_convolution_exactly() {
        let cases = [
            ((3, 3), (1, 1, 4, 16), true),
            ((3, 3), (5, 7, 20, 40), false),
            ((3, 3), (9, 300, 64, 126), true),
            ((3, 3), (7, 10, 112, 32), true),
            ((3, 3), (4, 11, 256, 192), false),
            ((3, 3), (8, 40, 128, 64), true),
            ((1, 5), (3, 7, 24, 32), true),
            ((1, 5), (2, 150, 384, 128), false),
            ((5, 1), (7, 3, 8, 48), false),
            ((5, 1), (9, 13, 384, 256), true),
        ];
        for (seed, &((kh, kw), (h, w, cin, cout), relu)) in cases.iter().enumerate() {
            let shape = ConvShape::new(cout, cin, kh, kw, 1, kh / 2, kw / 2);
            let conv = quantized(shape, seed as u64);
            let il = Layout {
                offset: 4,
                stride: cin + 8,
                ..Layout::dense(h, w, cin)
            };
            let ol = Layout {
                offset: 1,
                stride: cout + 3,
                ..Layout::dense(h, w, cout)
            };
            let input: Vec<u8> = noise(seed as u64 + 7, il.span())
                .iter()
                .map(|v| ((v + 1.0) * 127.9) as u8)
                .collect();
            let scalar = IsaToken::SCALAR;
            let mut direct = vec![7u8; ol.span()];
            conv2d(scalar, conv.weights(), &input, il, &mut direct, ol, relu);
            let (weights, stage) = (conv.weights(), conv.weights().stage);
            let q = QConv {
                w: stage.winograd().expect("a transformed form"),
                bias: weights.bias,
                requant: stage.requant(),
            };
            let row_len = ol.w * ol.stride;
            for isa in IsaToken::available() {
                for band in [h, 2, 3, 4, 5] {
                    let mut fast = vec![7u8; ol.span()];
                    let mut scratch = vec![0i32; SCRATCH];
                    for y in (0..h).step_by(band) {
                        let rows = y..(y + band).min(h);
                        let dst = &mut fast[y * row_len..];
                        qwinograd_conv2d(isa, q, &input, il, dst, ol, rows, relu, &mut scratch);
                    }
                    assert!(
                        fast == direct,
                        "{isa:?} {shape:?} {h}x{w}, bands of {band}: differs at {:?}",
                        fast.iter().zip(&direct).position(|(a, b)| a != b)
                    );
                }
            }
        }
    }

    /// The GRU's z and r gates concatenated keep their transformed form, and it is their outputs'.
    #[test]
    fn concatenated_outputs_match_the_direct_convolution() {
        let shape = ConvShape::new(32, 24, 1, 5, 1, 0, 2);
        let both = PackedConv::concat_outputs(&quantized(shape, 1), &quantized(shape, 1));
        let stage = both.weights().stage;
        let w = stage.winograd().expect("a transformed form");
        let (il, ol) = (Layout::dense(3, 9, 24), Layout::dense(3, 9, 64));
        let input: Vec<u8> = (0..il.span()).map(|i| (i * 73 % 256) as u8).collect();
        let mut direct = vec![0u8; ol.span()];
        let scalar = IsaToken::SCALAR;
        conv2d(scalar, both.weights(), &input, il, &mut direct, ol, false);
        for isa in IsaToken::available() {
            let q = QConv {
                w,
                bias: both.weights().bias,
                requant: stage.requant(),
            };
            let mut fast = vec![0u8; ol.span()];
            let mut scratch = vec![0i32; SCRATCH];
            qwinograd_conv2d(isa, q, &input, il, &mut fast, ol, 0..3, false, &mut scratch);
            assert_eq!(fast, direct, "{isa:?}");
        }
    }

    /// Each shape gets the algorithm with the fewest products whose largest sum the divider
    /// recovers, and none past every algorithm's range.
    #[test]
    fn each_shape_gets_the_largest_exact_algorithm() {
        let algorithm = |kh, kw, cin| {
            let shape = ConvShape::new(16, cin, kh, kw, 1, kh / 2, kw / 2);
            let wq = vec![1i8; 16 * cin * kh * kw];
            QWinograd::new(&shape, &wq, &vec![0; cin]).map(|w| w.algorithm)
        };
        assert_eq!(algorithm(3, 3, 112), Some(Algorithm::F4x4K3x3));
        assert_eq!(algorithm(3, 3, 116), Some(Algorithm::F3x3K3x3));
        assert_eq!(algorithm(3, 3, 1840), Some(Algorithm::F3x3K3x3));
        assert_eq!(algorithm(3, 3, 1844), None);
        assert_eq!(algorithm(1, 5, 1656), Some(Algorithm::F3K1x5));
        assert_eq!(algorithm(5, 1, 1656), Some(Algorithm::F3K5x1));
        assert_eq!(algorithm(1, 5, 1660), None);
        assert_eq!(algorithm(5, 5, 16), None);
    }

    /// The divider inverts every scale's multiples over the whole range it is used for.
    #[test]
    fn the_divider_is_exact_over_its_range() {
        for scale in [36, 576, 360] {
            let d = Divider::new(scale);
            let limit = 1i64 << (31 - scale.trailing_zeros());
            for q in [-limit, -limit + 1, -12345, -1, 0, 1, 7, 99991, limit - 1] {
                let y = (q * i64::from(scale)) as u64 as u32 as i32;
                assert_eq!(i64::from(d.quotient(y)), q, "{scale}·{q}");
            }
        }
    }
}

//! Winograd F(2×2, 3×3) for the float 3×3, stride-1, padding-1 convolutions (Lavin & Gray, 2016): each
//! 2×2 block of outputs from its 4×4 input patch with 16 multiplications per input–output channel
//! pair instead of 36. Per tile `d`: `V = Bᵀ d B`, then for each of the 16 positions ξ a matrix
//! product `M_ξ = V_ξ · U_ξ` over the channels (run by the direct convolution's own tiles as a 1×1
//! convolution), then `Y = Aᵀ M A`, the bias and the ReLU. `U = G g Gᵀ` is computed once when the
//! weights are packed. The direct convolution stays the reference: the scalar path runs it, and the
//! tests hold this one to it.

use super::conv::{conv_row, ConvElement, ConvShape, PackedConv};
use super::element::Quant;
use super::isa::Isa;
use super::layout::Layout;
use super::microkernel::{rows_per_tile, FloatElement};
use rayon::prelude::*;

/// Transform positions of a 4×4 tile.
const POSITIONS: usize = 16;
/// Input plus output channels a transformed convolution may have (so that a tile's buffers fit `SLOT`).
const MAX_CHANNELS: usize = 512;
/// Elements of one task's buffers (transformed inputs and products of a run of tiles): 1 MiB in f32,
/// so that they stay in a core's L2 (2 MiB here) between being written and being read.
const SLOT: usize = 256 * 1024;
/// Tasks a convolution is split into (each with its own slot); more than the cores of the machines
/// this is meant for, so that the last task does not leave a core idle for long.
const TASKS: usize = 4;

/// Elements of scratch `winograd_conv2d` needs (for any transformed convolution).
pub const SCRATCH: usize = TASKS * SLOT;

/// The transformed kernels of one convolution and its bias.
#[derive(Clone, Debug)]
pub struct Winograd<T: ConvElement> {
    cin: usize,
    cout: usize,
    /// `U_ξ` for each position, as a 1×1 convolution `cin → cout` without bias.
    products: Vec<PackedConv<T>>,
    bias: Vec<f32>,
}

/// `G g Gᵀ` of one 3×3 kernel, row-major 4×4.
fn transform_kernel(g: &[f32]) -> [f32; POSITIONS] {
    let column = |a: f32, b: f32, c: f32| [a, 0.5 * (a + b + c), 0.5 * (a - b + c), c];
    // Rows first: `G g` is 4×3, then each of its rows times Gᵀ.
    let mut gg = [[0f32; 3]; 4];
    for k in 0..3 {
        let col = column(g[k], g[3 + k], g[6 + k]);
        for (i, v) in col.into_iter().enumerate() {
            gg[i][k] = v;
        }
    }
    let mut u = [0f32; POSITIONS];
    for (i, row) in gg.iter().enumerate() {
        u[4 * i..4 * i + 4].copy_from_slice(&column(row[0], row[1], row[2]));
    }
    u
}

impl<T: FloatElement + ConvElement<Weight = T, Bias = f32>> Winograd<T> {
    /// The transformed form of a convolution of `shape` (PyTorch weight order), when it has one.
    pub fn new(shape: &ConvShape, weight: &[f32], bias: &[f32]) -> Option<Winograd<T>> {
        let s = shape;
        let applies = T::WINOGRAD
            && (s.kh, s.kw, s.stride, s.pad_h, s.pad_w) == (3, 3, 1, 1, 1)
            && s.cin + s.cout <= MAX_CHANNELS
            && s.cout >= 16;
        if !applies {
            return None;
        }
        let mut u = vec![0f32; POSITIONS * s.cout * s.cin];
        for (oi, g) in weight.chunks_exact(9).enumerate() {
            for (xi, v) in transform_kernel(g).into_iter().enumerate() {
                u[xi * s.cout * s.cin + oi] = v;
            }
        }
        let one = ConvShape::new(s.cout, s.cin, 1, 1, 1, 0, 0);
        Some(Winograd {
            cin: s.cin,
            cout: s.cout,
            products: u
                .chunks_exact(s.cout * s.cin)
                .map(|u| PackedConv::pack(one, u, None))
                .collect(),
            bias: bias.to_vec(),
        })
    }

    /// Multiplies weights and bias by `factor` (as `PackedConv::scale`).
    pub fn scale(&mut self, factor: f32) {
        self.products.iter_mut().for_each(|p| p.scale(factor));
        self.bias.iter_mut().for_each(|b| *b *= factor);
    }
}

/// `out = act(conv(input))` for the convolution `w` was made from (same contract as `conv2d`);
/// `scratch` holds at least `SCRATCH` elements.
#[allow(clippy::too_many_arguments)]
pub fn winograd_conv2d<T: ConvElement>(
    isa: Isa,
    w: &Winograd<T>,
    input: &[T],
    il: Layout,
    out: &mut [T],
    ol: Layout,
    relu: bool,
    scratch: &mut [T],
) {
    assert_eq!((il.c, ol.c), (w.cin, w.cout), "channels");
    assert_eq!(
        (il.h, il.w),
        (ol.h, ol.w),
        "a 3×3 stride-1 padding-1 convolution keeps the size"
    );
    assert!(input.len() >= il.span() && out.len() >= ol.span() && scratch.len() >= SCRATCH);
    let (tile_rows, tile_cols) = (ol.h.div_ceil(2), ol.w.div_ceil(2));
    let rows_per_task = tile_rows.div_ceil(TASKS);
    let row_len = ol.w * ol.stride;
    // Whole register tiles of pixels per product, where the slot holds them.
    let mr = rows_per_tile(isa);
    let fit = SLOT / (POSITIONS * (w.cin + w.cout));
    let tiles_per_run = if fit >= mr { fit / mr * mr } else { fit }.min(tile_cols);
    out[..ol.h * row_len]
        .par_chunks_mut(2 * rows_per_task * row_len)
        .zip(scratch[..SCRATCH].par_chunks_mut(SLOT))
        .enumerate()
        .for_each(|(task, (out_rows, slot))| {
            let first = task * rows_per_task;
            for ty in first..(first + rows_per_task).min(tile_rows) {
                for tx in (0..tile_cols).step_by(tiles_per_run) {
                    let run = Run {
                        ty,
                        tx,
                        count: tiles_per_run.min(tile_cols - tx),
                    };
                    let target = Target {
                        out: &mut *out_rows,
                        l: ol,
                        origin: 2 * first,
                        relu,
                    };
                    process(isa, w, input, il, run, slot, target);
                }
            }
        });
}

/// Where a run's outputs go: the output rows a task owns, the first of them output row `origin`.
struct Target<'a, T> {
    out: &'a mut [T],
    l: Layout,
    origin: usize,
    relu: bool,
}

/// One run of tiles with the transforms compiled for the ISA: they are plain loops, and the target
/// features let the compiler use the ISA's vector width for them (the products run the ISA's tiles).
fn process<T: ConvElement>(
    isa: Isa,
    w: &Winograd<T>,
    input: &[T],
    il: Layout,
    run: Run,
    slot: &mut [T],
    target: Target<T>,
) {
    match isa {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: the session only selects AVX-512 after detecting it; the function has no other
        // requirement (it is safe code compiled with more instructions available).
        Isa::Avx512 | Isa::Vnni => unsafe { process_avx512(isa, w, input, il, run, slot, target) },
        #[cfg(target_arch = "x86_64")]
        // SAFETY: as above, for AVX2 and FMA.
        Isa::Avx2 => unsafe { process_avx2(isa, w, input, il, run, slot, target) },
        _ => process_generic(isa, w, input, il, run, slot, target),
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bw,avx512vl,avx2,fma")]
fn process_avx512<T: ConvElement>(
    isa: Isa,
    w: &Winograd<T>,
    input: &[T],
    il: Layout,
    run: Run,
    slot: &mut [T],
    target: Target<T>,
) {
    process_generic(isa, w, input, il, run, slot, target)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn process_avx2<T: ConvElement>(
    isa: Isa,
    w: &Winograd<T>,
    input: &[T],
    il: Layout,
    run: Run,
    slot: &mut [T],
    target: Target<T>,
) {
    process_generic(isa, w, input, il, run, slot, target)
}

#[inline(always)]
fn process_generic<T: ConvElement>(
    isa: Isa,
    w: &Winograd<T>,
    input: &[T],
    il: Layout,
    run: Run,
    slot: &mut [T],
    target: Target<T>,
) {
    let (v, m) = slot.split_at_mut(POSITIONS * run.count * w.cin);
    transform_input(input, il, run, v);
    for (xi, product) in w.products.iter().enumerate() {
        let at = |c: usize| xi * run.count * c..(xi + 1) * run.count * c;
        conv_row(
            isa,
            product.weights(),
            &v[at(w.cin)],
            Layout::dense(1, run.count, w.cin),
            &mut m[at(w.cout)],
            Layout::dense(1, run.count, w.cout),
            0,
            false,
        );
    }
    transform_output(&m[..POSITIONS * run.count * w.cout], w, run, target);
}

/// `count` consecutive tiles of tile row `ty`, from tile column `tx`.
#[derive(Clone, Copy)]
struct Run {
    ty: usize,
    tx: usize,
    count: usize,
}

/// Channels transformed together: one 512-bit vector of f32.
const LANES: usize = 16;

/// `Bᵀ d B` of one 4×4 patch (row-major), lane by lane.
#[inline(always)]
fn input_patch<const N: usize>(d: &[[f32; N]; POSITIONS]) -> [[f32; N]; POSITIONS] {
    let mut t = [[0f32; N]; POSITIONS];
    let mut v = [[0f32; N]; POSITIONS];
    for l in 0..N {
        // Columns: t = Bᵀ d, with Bᵀ (a, b, c, d) = (a − c, b + c, c − b, b − d).
        for j in 0..4 {
            let (a, b, c, e) = (d[j][l], d[4 + j][l], d[8 + j][l], d[12 + j][l]);
            (t[j][l], t[4 + j][l], t[8 + j][l], t[12 + j][l]) = (a - c, b + c, c - b, b - e);
        }
        // Rows: V = t B, row i of which is Bᵀ of row i of t.
        for i in 0..4 {
            let (a, b, c, e) = (
                t[4 * i][l],
                t[4 * i + 1][l],
                t[4 * i + 2][l],
                t[4 * i + 3][l],
            );
            (
                v[4 * i][l],
                v[4 * i + 1][l],
                v[4 * i + 2][l],
                v[4 * i + 3][l],
            ) = (a - c, b + c, c - b, b - e);
        }
    }
    v
}

/// `Aᵀ M A` of one tile's 16 products (row-major), lane by lane: the 2×2 outputs, row-major.
#[inline(always)]
fn output_patch<const N: usize>(m: &[[f32; N]; POSITIONS]) -> [[f32; N]; 4] {
    let mut s = [[0f32; N]; 8];
    let mut y = [[0f32; N]; 4];
    for l in 0..N {
        // Columns: s = Aᵀ M, with Aᵀ (a, b, c, d) = (a + b + c, b − c − d).
        for j in 0..4 {
            let (a, b, c, e) = (m[j][l], m[4 + j][l], m[8 + j][l], m[12 + j][l]);
            (s[j][l], s[4 + j][l]) = (a + b + c, b - c - e);
        }
        for i in 0..2 {
            let (a, b, c, e) = (
                s[4 * i][l],
                s[4 * i + 1][l],
                s[4 * i + 2][l],
                s[4 * i + 3][l],
            );
            (y[2 * i][l], y[2 * i + 1][l]) = (a + b + c, b - c - e);
        }
    }
    y
}

/// Channel chunks `[start, start + N)` covering `0..c`: whole vectors, then single channels.
fn chunks(c: usize) -> impl Iterator<Item = (usize, usize)> {
    let whole = c / LANES * LANES;
    (0..whole)
        .step_by(LANES)
        .map(|s| (s, LANES))
        .chain((whole..c).map(|s| (s, 1)))
}

/// `V = Bᵀ d B` of every tile of `run` into `v` (`[ξ][tile][channel]`). Input outside the image is
/// zero (the padding).
#[inline(always)]
fn transform_input<T: ConvElement>(input: &[T], il: Layout, run: Run, v: &mut [T]) {
    let c = il.c;
    for tile in 0..run.count {
        let (y0, x0) = (2 * run.ty as isize - 1, 2 * (run.tx + tile) as isize - 1);
        let pixel: [Option<usize>; POSITIONS] = std::array::from_fn(|k| {
            let (y, x) = (y0 + (k / 4) as isize, x0 + (k % 4) as isize);
            let inside = (0..il.h as isize).contains(&y) && (0..il.w as isize).contains(&x);
            inside.then(|| il.at(y as usize, x as usize))
        });
        for (start, n) in chunks(c) {
            if n == LANES {
                input_chunk::<T, LANES>(input, il.q, &pixel, start, v, run.count, tile, c);
            } else {
                input_chunk::<T, 1>(input, il.q, &pixel, start, v, run.count, tile, c);
            }
        }
    }
}

#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn input_chunk<T: ConvElement, const N: usize>(
    input: &[T],
    q: Quant,
    pixel: &[Option<usize>; POSITIONS],
    start: usize,
    v: &mut [T],
    count: usize,
    tile: usize,
    c: usize,
) {
    let mut d = [[0f32; N]; POSITIONS];
    for (row, at) in d.iter_mut().zip(pixel) {
        if let Some(at) = at {
            let src: &[T; N] = input[at + start..][..N].try_into().expect("N values");
            *row = src.map(|e| e.decode(q));
        }
    }
    for (xi, row) in input_patch(&d).iter().enumerate() {
        let dst: &mut [T; N] = (&mut v[(xi * count + tile) * c + start..][..N])
            .try_into()
            .expect("N values");
        *dst = row.map(|value| T::encode(value, Quant::IDENTITY));
    }
}

/// `Y = Aᵀ M A` plus the bias (and ReLU) of every tile of `run`, written to the output rows the task
/// owns.
#[inline(always)]
fn transform_output<T: ConvElement>(m: &[T], w: &Winograd<T>, run: Run, mut target: Target<T>) {
    let c = w.cout;
    for tile in 0..run.count {
        let (y0, x0) = (2 * run.ty, 2 * (run.tx + tile));
        let pixel: [Option<usize>; 4] = std::array::from_fn(|k| {
            let (oy, ox) = (y0 + k / 2, x0 + k % 2);
            (oy < target.l.h && ox < target.l.w).then(|| target.l.at(oy - target.origin, ox))
        });
        for (start, n) in chunks(c) {
            if n == LANES {
                output_chunk::<T, LANES>(m, w, &pixel, start, run.count, tile, &mut target);
            } else {
                output_chunk::<T, 1>(m, w, &pixel, start, run.count, tile, &mut target);
            }
        }
    }
}

#[inline(always)]
fn output_chunk<T: ConvElement, const N: usize>(
    m: &[T],
    w: &Winograd<T>,
    pixel: &[Option<usize>; 4],
    start: usize,
    count: usize,
    tile: usize,
    target: &mut Target<T>,
) {
    let c = w.cout;
    let products: [[f32; N]; POSITIONS] = std::array::from_fn(|xi| {
        let src: &[T; N] = m[(xi * count + tile) * c + start..][..N]
            .try_into()
            .expect("N values");
        src.map(|e| e.decode(Quant::IDENTITY))
    });
    let bias: &[f32; N] = w.bias[start..][..N].try_into().expect("N values");
    for (values, at) in output_patch(&products).iter().zip(pixel) {
        if let Some(at) = at {
            let dst: &mut [T; N] = (&mut target.out[at + start..][..N])
                .try_into()
                .expect("N values");
            let mut y = [0f32; N];
            for l in 0..N {
                y[l] = values[l] + bias[l];
            }
            if target.relu {
                y = y.map(|v| v.max(0.0));
            }
            *dst = y.map(|v| T::encode(v, target.l.q));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kernels::conv2d;

    /// A deterministic pseudo-random sequence in [-1, 1).
    fn noise(seed: u64, len: usize) -> Vec<f32> {
        let mut x = seed.wrapping_mul(0x9e37_79b9_7f4a_7c15) | 1;
        (0..len)
            .map(|_| {
                x ^= x << 13;
                x ^= x >> 7;
                x ^= x << 17;
                (x >> 40) as f32 / (1u64 << 23) as f32 - 1.0
            })
            .collect()
    }

    /// Against the direct convolution on every ISA this CPU has: odd and even sizes (tiles cut by the
    /// border), more tile columns than one run holds, channel ranges of wider tensors on both sides,
    /// with and without ReLU.
    #[test]
    fn matches_the_direct_convolution() {
        let cases = [
            (1, 1, 3, 16, true),
            (5, 7, 16, 32, false),
            (8, 9, 40, 48, true),
            (6, 300, 64, 64, false),
            (3, 40, 256, 128, true),
        ];
        for (seed, &(h, w, cin, cout, relu)) in cases.iter().enumerate() {
            let shape = ConvShape::new(cout, cin, 3, 3, 1, 1, 1);
            let weight = noise(seed as u64, cout * cin * 9);
            let bias = noise(seed as u64 + 100, cout);
            let conv = PackedConv::<f32>::pack(shape, &weight, Some(&bias));
            let wino = conv.weights().winograd.expect("a Winograd form");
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
            let input = noise(seed as u64 + 200, il.span());
            for isa in Isa::available() {
                let mut direct = vec![7.0f32; ol.span()];
                conv2d(isa, conv.weights(), &input, il, &mut direct, ol, relu);
                let mut fast = direct.clone();
                fast.iter_mut().for_each(|v| *v = -3.0);
                let mut scratch = vec![0f32; SCRATCH];
                winograd_conv2d(isa, wino, &input, il, &mut fast, ol, relu, &mut scratch);
                let scale = direct.iter().fold(1f32, |m, v| m.max(v.abs()));
                for (i, (a, b)) in fast.iter().zip(&direct).enumerate() {
                    let in_view = (i % ol.stride).wrapping_sub(ol.offset) < cout;
                    let expected = if in_view { *b } else { -3.0 };
                    assert!(
                        (a - expected).abs() <= 2e-6 * scale,
                        "{isa:?} {h}x{w} {cin}->{cout}: element {i}: {a} against {expected}"
                    );
                }
            }
        }
    }

    #[test]
    fn only_stride_1_padding_1_3x3_float_convolutions_have_one() {
        let form = |shape: ConvShape| {
            let n = shape.cout * shape.cin * shape.taps();
            PackedConv::<f32>::pack(shape, &vec![0.5; n], None)
                .weights()
                .winograd
                .is_some()
        };
        assert!(form(ConvShape::new(32, 8, 3, 3, 1, 1, 1)));
        assert!(!form(ConvShape::new(32, 8, 3, 3, 2, 1, 1)));
        assert!(!form(ConvShape::new(32, 8, 1, 5, 1, 0, 2)));
        assert!(!form(ConvShape::new(32, 8, 3, 3, 1, 0, 0)));
        assert!(!form(ConvShape::new(2, 8, 3, 3, 1, 1, 1)));
        let n = 32 * 8 * 9;
        let half = PackedConv::<half::f16>::pack(
            ConvShape::new(32, 8, 3, 3, 1, 1, 1),
            &vec![0.5; n],
            None,
        );
        assert!(half.weights().winograd.is_none());
    }
}

//! Winograd minimal filtering for the int8 profile's stride-1 3×3, 1×5 and 5×1 convolutions, in
//! exact integer arithmetic, for CPUs without VNNI: F(4×4, 3×3) makes 36 products per 16 outputs and
//! input channel instead of 144, F(3×3, 3×3) 25 per 9 instead of 81, F(4, 5) 8 per 4 instead of 20.
//! The stride-1 1×1 convolutions run here too, as the trivial F(1×1, 1×1) (`Pointwise`), for the
//! product tile's sake.
//!
//! Each algorithm is a Toom–Cook table in integers (`Toom`): `Bᵀ` and `G` (the powers of each point)
//! are integer matrices, and `Aᵀ` carries every fraction times a common `scale`. The input codes less
//! their zero points (so that the padding is real zero) transform to values that fit i16 (so the
//! transform runs in i16, exact modulo 2¹⁶), and so do the transformed kernels, so each product is
//! one lane of `vpmaddwd` over a pair of input channels.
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
    for_each_run, output_pixels, patch_pixels, separable, times, transform_3x3, Geometry, Ring,
    RunGeometry, Target, Tiles, SLOT,
};
use std::num::Wrapping;
use std::ops::{Add, Mul, Range, Sub};

/// Elements of scratch `qwinograd_conv2d` needs (as i32).
pub const SCRATCH: usize = super::winograd::SCRATCH;

/// The ring the kernel transforms and the sums run in.
type Z = Wrapping<i32>;

/// `N` channels of one value as an array: the reference form of the transforms' vectors
/// (`Portable`), and the 4-channel tail of every ISA's transforms.
#[derive(Clone, Copy)]
struct Lanes<T, const N: usize>([T; N]);

/// Transformed inputs: exact in i16 modulo 2¹⁶, as their true values fit i16 (`Exact::fits`).
type Codes<const N: usize> = Lanes<Wrapping<i16>, N>;

/// Products and their output transform.
type Sums = Lanes<Z, LANES>;

/// The values of a patch's positions, each a vector of channels (`separable`'s one lane).
type Patch<R, const P: usize> = [[R; 1]; P];

impl<T: Copy + Default, const N: usize> Default for Lanes<T, N> {
    fn default() -> Self {
        Lanes([T::default(); N])
    }
}

macro_rules! lane_wise {
    ($op:ident, $f:ident) => {
        impl<T: Copy + $op<Output = T>, const N: usize> $op for Lanes<T, N> {
            type Output = Self;
            #[inline(always)]
            fn $f(mut self, other: Self) -> Self {
                for (a, b) in self.0.iter_mut().zip(other.0) {
                    *a = a.$f(b);
                }
                self
            }
        }
    };
}
lane_wise!(Add, add);
lane_wise!(Sub, sub);
lane_wise!(Mul, mul);

impl<T: Copy + Default + Add<Output = T> + Sub<Output = T> + Mul<Output = T>, const N: usize> Ring
    for Lanes<T, N>
{
}

/// A ring the tables' integer entries map into.
trait Integers: Ring {
    fn of(entry: i32) -> Self;
}

impl<const N: usize> Integers for Codes<N> {
    /// Entries of `Bᵀ` are small (`Exact::V_BOUND` fits i16).
    #[inline(always)]
    fn of(entry: i32) -> Self {
        Lanes([Wrapping(entry as i16); N])
    }
}

impl Integers for Sums {
    #[inline(always)]
    fn of(entry: i32) -> Self {
        Lanes([Wrapping(entry); LANES])
    }
}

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

/// F(4, 5) on the points 0, ±1, ±2, ±½, ∞ (½'s powers times 16).
const F4K5: Toom<8, 4, 5> = Toom {
    bt: [
        [4, 0, -21, 0, 21, 0, -4, 0],
        [0, -4, -4, 17, 17, -4, -4, 0],
        [0, 4, -4, -17, 17, 4, -4, 0],
        [0, 2, 1, -10, -5, 8, 4, 0],
        [0, -2, 1, 10, -5, -8, 4, 0],
        [0, 4, 8, -5, -10, 1, 2, 0],
        [0, -4, 8, 5, -10, -1, 2, 0],
        [0, -4, 0, 21, 0, -21, 0, 4],
    ],
    g: [
        [1, 0, 0, 0, 0],
        [1, 1, 1, 1, 1],
        [1, -1, 1, -1, 1],
        [1, 2, 4, 8, 16],
        [1, -2, 4, -8, 16],
        [16, 8, 4, 2, 1],
        [16, -8, 4, -2, 1],
        [0, 0, 0, 0, 1],
    ],
    at: [
        [90, 20, 20, 1, 1, 8, 8, 0],
        [0, 20, -20, 2, -2, 4, -4, 0],
        [0, 20, 20, 4, 4, 2, 2, 0],
        [0, 20, -20, 8, -8, 1, -1, 90],
    ],
    scale: 360,
};

/// `m x` in the ring.
#[inline(always)]
fn apply<R: Integers, const I: usize, const O: usize>(m: &[[i32; I]; O], x: [R; I]) -> [R; O] {
    let mut y = [R::default(); O];
    for (y, row) in y.iter_mut().zip(m) {
        for (&entry, &x) in row.iter().zip(&x) {
            *y = *y + R::of(entry) * x;
        }
    }
    y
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
    /// F(4, 5) along rows: 1×5 kernel, padding (0, 2).
    F4K1x5,
    /// F(4, 5) along columns: 5×1 kernel, padding (2, 0).
    F4K5x1,
    /// F(1×1, 1×1), no transform: a 1×1 kernel, unpadded.
    Pointwise,
}

/// An exact scheme: its transforms, the factor its outputs carry, and the largest transformed input
/// (from codes less zero points, |d| ≤ 255) and kernel (from |g| ≤ 127) it makes.
trait Exact<const P: usize, const O: usize>: Geometry<P, O> {
    const SCALE: i32;
    const V_BOUND: i64;
    const U_BOUND: i64;
    const DIVIDER: Divider = Divider::new(Self::SCALE);
    fn kernel(g: &[i32]) -> Vec<i32>;
    /// `Bᵀ d B` of one patch (row-major).
    fn input<R: Integers>(d: &Patch<R, P>) -> Patch<R, P>;
    /// `Aᵀ M A` of one tile's products: its outputs, row-major, times `SCALE`.
    fn output<R: Integers>(m: &Patch<R, P>) -> Patch<R, O>;

    /// Whether the scheme is exact for a convolution of shape `s` whose direct sums lie in `sums`,
    /// and a run of its tiles fits a slot: the sums within the `Divider`'s range (the transformed
    /// values fit i16 and their pair sums i32 for every shape, checked when compiled).
    fn fits(s: &ConvShape, sums: SumRange) -> bool {
        const {
            let i16_max = i16::MAX as i64;
            assert!(Self::V_BOUND <= i16_max && Self::U_BOUND <= i16_max);
            assert!(2 * Self::V_BOUND * Self::U_BOUND <= i32::MAX as i64);
        };
        let limit = 1i64 << (31 - Self::SCALE.trailing_zeros());
        let slot = P * (s.cin / 2 + s.cout.next_multiple_of(LANES));
        -limit <= sums.min && sums.max < limit && slot <= SLOT
    }
}

/// The least and greatest sum `Σ w · (code − zero)` a convolution's weights can make over every
/// input: each weight's term at whichever end of its channel's codes (0 or 255) gives the extreme.
/// Real weights reach a fraction of the worst case `cin · taps · 255 · 127`, so this admits the
/// algorithms with more scale (fewer products) to wider layers than the worst case would.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
struct SumRange {
    min: i64,
    max: i64,
}

impl SumRange {
    /// Over the output channels of `wq` (PyTorch order) with input zero points `zeros`.
    fn of(s: &ConvShape, wq: &[i8], zeros: &[i32]) -> SumRange {
        let mut range = SumRange { min: 0, max: 0 };
        for filter in wq.chunks_exact(s.cin * s.taps()) {
            let (mut min, mut max) = (0, 0);
            for (g, &zero) in filter.chunks_exact(s.taps()).zip(zeros) {
                let (lo, hi) = (-i64::from(zero), 255 - i64::from(zero));
                for &w in g {
                    let (a, b) = (i64::from(w) * lo, i64::from(w) * hi);
                    min += a.min(b);
                    max += a.max(b);
                }
            }
            range.min = range.min.min(min);
            range.max = range.max.max(max);
        }
        range
    }
}

/// F(m×m, 3×3) from the 1-D table: both transforms applied along columns and then rows.
struct Square<const A: usize, const M: usize>;

macro_rules! square {
    ($toom:ident, $a:literal, $m:literal) => {
        impl Geometry<{ $a * $a }, { $m * $m }> for Square<$a, $m> {
            const TILE: (usize, usize) = ($m, $m);
            const PATCH: (usize, usize) = ($a, $a);
            const PAD: (usize, usize) = (1, 1);
        }

        impl Exact<{ $a * $a }, { $m * $m }> for Square<$a, $m> {
            const SCALE: i32 = $toom.scale * $toom.scale;
            const V_BOUND: i64 = 255 * gain(&$toom.bt).pow(2);
            const U_BOUND: i64 = 127 * gain(&$toom.g).pow(2);
            fn kernel(g: &[i32]) -> Vec<i32> {
                transform_3x3(std::array::from_fn(|i| g[i]), &$toom.g)
            }

            #[inline(always)]
            fn input<R: Integers>(d: &Patch<R, { $a * $a }>) -> Patch<R, { $a * $a }> {
                separable(
                    d,
                    #[inline(always)]
                    |x| apply(&$toom.bt, x),
                )
            }

            #[inline(always)]
            fn output<R: Integers>(m: &Patch<R, { $a * $a }>) -> Patch<R, { $m * $m }> {
                separable(
                    m,
                    #[inline(always)]
                    |x| apply(&$toom.at, x),
                )
            }
        }
    };
}
square!(F3K3, 5, 3);
square!(F4K3, 6, 4);

/// F(4, 5) along rows (1×5 kernel) or, `ALONG_COLUMNS`, along columns (5×1).
struct F4K5Line<const ALONG_COLUMNS: bool>;

impl<const ALONG_COLUMNS: bool> Geometry<8, 4> for F4K5Line<ALONG_COLUMNS> {
    const TILE: (usize, usize) = if ALONG_COLUMNS { (4, 1) } else { (1, 4) };
    const PATCH: (usize, usize) = if ALONG_COLUMNS { (8, 1) } else { (1, 8) };
    const PAD: (usize, usize) = if ALONG_COLUMNS { (2, 0) } else { (0, 2) };
}

impl<const ALONG_COLUMNS: bool> Exact<8, 4> for F4K5Line<ALONG_COLUMNS> {
    const SCALE: i32 = F4K5.scale;
    const V_BOUND: i64 = 255 * gain(&F4K5.bt);
    const U_BOUND: i64 = 127 * gain(&F4K5.g);
    fn kernel(g: &[i32]) -> Vec<i32> {
        times(&F4K5.g, std::array::from_fn(|k| g[k])).to_vec()
    }

    #[inline(always)]
    fn input<R: Integers>(d: &Patch<R, 8>) -> Patch<R, 8> {
        one_line(&F4K5.bt, d)
    }

    #[inline(always)]
    fn output<R: Integers>(m: &Patch<R, 8>) -> Patch<R, 4> {
        one_line(&F4K5.at, m)
    }
}

/// The trivial scheme: a 1×1 convolution's products are its own sums. It runs on the pair-product
/// tile, which makes two products per `vpmaddwd` lane from operands made once per pixel and kernel,
/// where the direct tile decodes its 4-wide dot into even and odd halves for every product.
struct Pointwise;

impl Geometry<1, 1> for Pointwise {
    const TILE: (usize, usize) = (1, 1);
    const PATCH: (usize, usize) = (1, 1);
    const PAD: (usize, usize) = (0, 0);
}

impl Exact<1, 1> for Pointwise {
    const SCALE: i32 = 1;
    const V_BOUND: i64 = 255;
    const U_BOUND: i64 = 127;
    fn kernel(g: &[i32]) -> Vec<i32> {
        g.to_vec()
    }

    #[inline(always)]
    fn input<R: Integers>(d: &Patch<R, 1>) -> Patch<R, 1> {
        *d
    }

    #[inline(always)]
    fn output<R: Integers>(m: &Patch<R, 1>) -> Patch<R, 1> {
        *m
    }
}

/// `apply` to a 1-D patch.
#[inline(always)]
fn one_line<R: Integers, const I: usize, const O: usize>(
    m: &[[i32; I]; O],
    x: &Patch<R, I>,
) -> Patch<R, O> {
    let mut column = [R::default(); I];
    for (c, [v]) in column.iter_mut().zip(x) {
        *c = *v;
    }
    let mut y = [[R::default()]; O];
    for (y, v) in y.iter_mut().zip(apply(m, column)) {
        y[0] = v;
    }
    y
}

/// Two i16 values in one i32, `lo` in the low half: the operand order of `vpmaddwd`.
#[inline(always)]
fn pair(lo: i16, hi: i16) -> i32 {
    (u32::from(lo as u16) | u32::from(hi as u16) << 16) as i32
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
    /// The input's zero point per channel (0..=255).
    zeros: Vec<i16>,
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
        let sums = SumRange::of(s, wq, input_zeros);
        type Kernel = fn(&[i32]) -> Vec<i32>;
        let (algorithm, positions, kernel): (_, usize, Kernel) =
            match (s.kh, s.kw, s.pad_h, s.pad_w) {
                (3, 3, 1, 1) if Square::<6, 4>::fits(s, sums) => {
                    (Algorithm::F4x4K3x3, 36, Square::<6, 4>::kernel)
                }
                (3, 3, 1, 1) if Square::<5, 3>::fits(s, sums) => {
                    (Algorithm::F3x3K3x3, 25, Square::<5, 3>::kernel)
                }
                (1, 5, 0, 2) if F4K5Line::<false>::fits(s, sums) => {
                    (Algorithm::F4K1x5, 8, F4K5Line::<false>::kernel)
                }
                (5, 1, 2, 0) if F4K5Line::<true>::fits(s, sums) => {
                    (Algorithm::F4K5x1, 8, F4K5Line::<true>::kernel)
                }
                (1, 1, 0, 0) if Pointwise::fits(s, sums) => {
                    (Algorithm::Pointwise, 1, Pointwise::kernel)
                }
                _ => return None,
            };
        let (kp, cp) = (s.cin / 2, s.cout.next_multiple_of(LANES));
        let mut u = vec![0i32; positions * kp * cp];
        for (oi, filter) in wq.chunks_exact(s.cin * s.taps()).enumerate() {
            for (ii, g) in filter.chunks_exact(s.taps()).enumerate() {
                let g: Vec<i32> = g.iter().map(|&v| i32::from(v)).collect();
                for (xi, v) in kernel(&g).into_iter().enumerate() {
                    let v = i16::try_from(v).expect("transformed kernels fit i16 (U_BOUND)");
                    let panel = xi * cp + oi / LANES * LANES;
                    let at = &mut u[(panel * kp) + ii / 2 * LANES + oi % LANES];
                    let (lo, hi) = halves(*at);
                    *at = if ii % 2 == 0 {
                        pair(v, hi as i16)
                    } else {
                        pair(lo as i16, v)
                    };
                }
            }
        }
        Some(QWinograd {
            algorithm,
            cin: s.cin,
            cout: s.cout,
            u,
            zeros: input_zeros
                .iter()
                .map(|&z| i16::try_from(z).expect("zero points are codes"))
                .collect(),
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
        Algorithm::F4K1x5 => run::<F4K5Line<false>, 8, 4>(&job, first, out, scratch),
        Algorithm::F4K5x1 => run::<F4K5Line<true>, 8, 4>(&job, first, out, scratch),
        Algorithm::Pointwise => run::<Pointwise, 1, 1>(&job, first, out, scratch),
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
        match job.isa.isa() {
            #[cfg(target_arch = "x86_64")]
            // SAFETY: an `IsaToken` is only made for a family the CPU has; each of these has AVX2
            // and FMA.
            Isa::Avx2 | Isa::Avx512 | Isa::Vnni => unsafe {
                x86::process_avx2::<S, P, O>(job, tiles, slot, target)
            },
            _ => process::<S, P, O, Portable>(job, tiles, slot, target),
        }
    });
}

/// How a run holds 16 channels of a transform: `Lanes` arrays (the reference, any CPU) or AVX2
/// registers (`x86::Avx2`), with the loads and stores at each end.
trait Vectors {
    type Codes: Integers;
    type Sums: Integers;
    /// Input codes less their zero points.
    fn codes(src: &[u8; LANES], zeros: &[i16; LANES]) -> Self::Codes;
    /// Transformed inputs as the channel pairs of `vpmaddwd` (`pair`).
    fn store_pairs(v: Self::Codes, dst: &mut [i32; LANES / 2]);
    fn sums(m: &[i32; LANES]) -> Self::Sums;
    /// `bias + y / divisor` requantized, the first `dst.len()` codes stored.
    fn store_outputs(
        y: Self::Sums,
        divider: Divider,
        bias: &[i32; LANES],
        out: OutputStage,
        dst: &mut [u8],
    );
}

/// Where 16 outputs of one requantization panel go through the output stage.
#[derive(Clone, Copy)]
struct OutputStage<'a> {
    rq: &'a Requant,
    lane: usize,
    relu: bool,
}

/// The reference: arrays of lanes, whatever the CPU.
struct Portable;

impl Vectors for Portable {
    type Codes = Codes<LANES>;
    type Sums = Sums;

    #[inline(always)]
    fn codes(src: &[u8; LANES], zeros: &[i16; LANES]) -> Codes<LANES> {
        codes(src, zeros)
    }

    #[inline(always)]
    fn store_pairs(v: Codes<LANES>, dst: &mut [i32; LANES / 2]) {
        store_pairs(v, dst)
    }

    #[inline(always)]
    fn sums(m: &[i32; LANES]) -> Sums {
        Lanes(m.map(Wrapping))
    }

    #[inline(always)]
    fn store_outputs(
        y: Sums,
        divider: Divider,
        bias: &[i32; LANES],
        out: OutputStage,
        dst: &mut [u8],
    ) {
        let mut acc = *bias;
        for (a, v) in acc.iter_mut().zip(y.0) {
            *a = a.wrapping_add(divider.quotient(v.0));
        }
        store_codes(IsaToken::SCALAR, &acc, out.rq, out.lane, out.relu, dst);
    }
}

#[inline(always)]
fn codes<const N: usize>(src: &[u8; N], zeros: &[i16; N]) -> Codes<N> {
    let mut d = Lanes::default();
    for ((d, &code), &zero) in d.0.iter_mut().zip(src).zip(zeros) {
        *d = Wrapping(i16::from(code) - zero);
    }
    d
}

#[inline(always)]
fn store_pairs<const N: usize>(v: Codes<N>, dst: &mut [i32]) {
    for (k, p) in dst.iter_mut().enumerate() {
        *p = pair(v.0[2 * k].0, v.0[2 * k + 1].0);
    }
}

/// One run of tiles: `V` of each tile, the products `M_ξ = V_ξ · U_ξ` of each position, `Y`.
#[inline(always)]
fn process<S: Exact<P, O>, const P: usize, const O: usize, V: Vectors>(
    job: &Job,
    tiles: Tiles,
    slot: &mut [i32],
    target: Target<u8>,
) {
    let w = job.conv.w;
    let (kp, cp, n) = (w.cin / 2, w.padded_cout(), tiles.count);
    let (v, m) = slot.split_at_mut(P * n * kp);
    transform_input::<S, P, O, V>(job, tiles, v);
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
    transform_output::<S, P, O, V>(job, &m[..P * n * cp], tiles, target);
}

/// `V` of every tile of the run into `v` (`[ξ][tile][channel pair]`).
#[inline(always)]
fn transform_input<S: Exact<P, O>, const P: usize, const O: usize, V: Vectors>(
    job: &Job,
    tiles: Tiles,
    v: &mut [i32],
) {
    let cin = job.il.c;
    let whole = cin / LANES * LANES;
    // Patches made once per run and overwritten whole per chunk (one per chunk would be zeroed
    // by a call to `memset` each time).
    let (mut d, mut d4) = ([[V::Codes::default()]; P], [[Codes::<4>::default()]; P]);
    for tile in 0..tiles.count {
        let pixel = patch_pixels::<S, P, O>(tiles, tile, job.il);
        let at = |xi: usize| (xi * tiles.count + tile) * cin / 2;
        for start in (0..whole).step_by(LANES) {
            patch(job, &pixel, start, V::codes, &mut d);
            for (xi, [row]) in S::input(&d).into_iter().enumerate() {
                let dst = &mut v[at(xi) + start / 2..][..LANES / 2];
                V::store_pairs(row, dst.try_into().expect("LANES / 2 pairs"));
            }
        }
        // Int8 convolutions have channels in fours.
        for start in (whole..cin).step_by(4) {
            patch(job, &pixel, start, codes, &mut d4);
            for (xi, [row]) in S::input(&d4).into_iter().enumerate() {
                store_pairs(row, &mut v[at(xi) + start / 2..][..2]);
            }
        }
    }
}

/// The codes less zero points of channels `start..start + N` of a tile's patch (zero outside)
/// into `d`.
#[inline(always)]
fn patch<const P: usize, const N: usize, R: Integers>(
    job: &Job,
    pixel: &[Option<usize>; P],
    start: usize,
    codes: impl Fn(&[u8; N], &[i16; N]) -> R,
    d: &mut Patch<R, P>,
) {
    let zeros: &[i16; N] = job.conv.w.zeros[start..][..N].try_into().expect("N values");
    for ([d], px) in d.iter_mut().zip(pixel) {
        *d = match px {
            Some(px) => codes(
                job.input[px + start..][..N].try_into().expect("N values"),
                zeros,
            ),
            None => R::default(),
        };
    }
}

/// `Y / SCALE` plus the bias, requantized, of every tile of the run, into the rows the task owns.
#[inline(always)]
fn transform_output<S: Exact<P, O>, const P: usize, const O: usize, V: Vectors>(
    job: &Job,
    m: &[i32],
    tiles: Tiles,
    mut target: Target<u8>,
) {
    let cp = job.conv.w.padded_cout();
    // Made once per run, as the input patches are.
    let mut products = [[V::Sums::default()]; P];
    for tile in 0..tiles.count {
        let pixel = output_pixels::<S, P, O>(tiles, tile, job.ol, target.origin);
        let at = |xi: usize| (xi * tiles.count + tile) * cp;
        for start in (0..cp).step_by(LANES) {
            output_chunk::<S, P, O, V>(job, m, &pixel, start, at, &mut target, &mut products);
        }
    }
}

#[inline(always)]
fn output_chunk<S: Exact<P, O>, const P: usize, const O: usize, V: Vectors>(
    job: &Job,
    m: &[i32],
    pixel: &[Option<usize>; O],
    start: usize,
    at: impl Fn(usize) -> usize,
    target: &mut Target<u8>,
    products: &mut Patch<V::Sums, P>,
) {
    for (xi, [sums]) in products.iter_mut().enumerate() {
        *sums = V::sums(m[at(xi) + start..][..LANES].try_into().expect("LANES sums"));
    }
    // A chunk lies inside one requantization panel (LANES divides NR).
    let stage = OutputStage {
        rq: &job.conv.requant[start / NR],
        lane: start % NR,
        relu: job.relu,
    };
    let n = LANES.min(job.conv.w.cout - start);
    let mut bias = [0i32; LANES];
    bias[..n].copy_from_slice(&job.conv.bias[start..][..n]);
    for ([y], px) in S::output(products).into_iter().zip(pixel) {
        if let Some(px) = px {
            let dst = &mut target.out[px + start..][..n];
            V::store_outputs(y, S::DIVIDER, &bias, stage, dst);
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
    use super::{
        process, Divider, Exact, Integers, Job, OutputStage, PairProducts, Ring, Target, Tiles,
        Vectors, LANES, PRODUCT_ROWS,
    };
    use crate::kernels::requant::x86::store_codes_256;
    use std::arch::x86_64::*;
    use std::ops::{Add, Mul, Sub};

    /// `super::process` with its transforms in AVX2 registers.
    ///
    /// SAFETY (caller): the CPU has AVX2 and FMA.
    #[target_feature(enable = "avx2,fma")]
    pub unsafe fn process_avx2<S: Exact<P, O>, const P: usize, const O: usize>(
        job: &Job,
        tiles: Tiles,
        slot: &mut [i32],
        target: Target<u8>,
    ) {
        process::<S, P, O, Avx2>(job, tiles, slot, target)
    }

    pub struct Avx2;

    /// 16 channels in i16, one register. Values of this type and of `Dwords` are only made and used
    /// in `process_avx2` (the types are private to the int8 Winograd, and nothing else makes
    /// them), so every AVX2 instruction their operations run is one the CPU has.
    #[derive(Clone, Copy)]
    pub struct Words(__m256i);

    /// 16 channels in i32, two registers.
    #[derive(Clone, Copy)]
    pub struct Dwords([__m256i; 2]);

    macro_rules! vector_ring {
        ($t:ident, $zero:expr, $splat:expr, $add:ident, $sub:ident, $mul:ident) => {
            impl Default for $t {
                #[inline(always)]
                fn default() -> Self {
                    // SAFETY: see `Words`.
                    unsafe { $zero }
                }
            }
            impl Add for $t {
                type Output = Self;
                #[inline(always)]
                fn add(self, other: Self) -> Self {
                    // SAFETY: see `Words`.
                    unsafe { self.zip(other, |a, b| $add(a, b)) }
                }
            }
            impl Sub for $t {
                type Output = Self;
                #[inline(always)]
                fn sub(self, other: Self) -> Self {
                    // SAFETY: see `Words`.
                    unsafe { self.zip(other, |a, b| $sub(a, b)) }
                }
            }
            impl Mul for $t {
                type Output = Self;
                #[inline(always)]
                fn mul(self, other: Self) -> Self {
                    // SAFETY: see `Words`.
                    unsafe { self.zip(other, |a, b| $mul(a, b)) }
                }
            }
            impl Ring for $t {}
            impl Integers for $t {
                #[inline(always)]
                fn of(entry: i32) -> Self {
                    // SAFETY: see `Words`.
                    unsafe { $splat(entry) }
                }
            }
        };
    }

    impl Words {
        #[inline(always)]
        fn zip(self, other: Self, f: impl Fn(__m256i, __m256i) -> __m256i) -> Self {
            Words(f(self.0, other.0))
        }
    }

    impl Dwords {
        #[inline(always)]
        fn zip(self, other: Self, f: impl Fn(__m256i, __m256i) -> __m256i) -> Self {
            Dwords([f(self.0[0], other.0[0]), f(self.0[1], other.0[1])])
        }
    }

    vector_ring!(
        Words,
        Words(_mm256_setzero_si256()),
        // Entries of `Bᵀ` fit i16 (`Exact::V_BOUND`).
        |e: i32| Words(_mm256_set1_epi16(e as i16)),
        _mm256_add_epi16,
        _mm256_sub_epi16,
        _mm256_mullo_epi16
    );
    vector_ring!(
        Dwords,
        Dwords([_mm256_setzero_si256(); 2]),
        |e: i32| Dwords([_mm256_set1_epi32(e); 2]),
        _mm256_add_epi32,
        _mm256_sub_epi32,
        _mm256_mullo_epi32
    );

    impl Vectors for Avx2 {
        type Codes = Words;
        type Sums = Dwords;

        #[inline(always)]
        fn codes(src: &[u8; LANES], zeros: &[i16; LANES]) -> Words {
            // SAFETY: see `Words`; both loads read the 16 elements of their arrays.
            unsafe {
                let codes = _mm256_cvtepu8_epi16(_mm_loadu_si128(src.as_ptr().cast()));
                Words(_mm256_sub_epi16(
                    codes,
                    _mm256_loadu_si256(zeros.as_ptr().cast()),
                ))
            }
        }

        #[inline(always)]
        fn store_pairs(v: Words, dst: &mut [i32; LANES / 2]) {
            // SAFETY: see `Words`; 16 i16 in channel order are the 8 pairs, 32 bytes of `dst`.
            unsafe { _mm256_storeu_si256(dst.as_mut_ptr().cast(), v.0) }
        }

        #[inline(always)]
        fn sums(m: &[i32; LANES]) -> Dwords {
            // SAFETY: see `Words`; the loads read the 16 elements of `m`.
            unsafe {
                Dwords([
                    _mm256_loadu_si256(m.as_ptr().cast()),
                    _mm256_loadu_si256(m.as_ptr().add(8).cast()),
                ])
            }
        }

        #[inline(always)]
        fn store_outputs(
            y: Dwords,
            divider: Divider,
            bias: &[i32; LANES],
            out: OutputStage,
            dst: &mut [u8],
        ) {
            assert!(out.lane + LANES <= super::NR && dst.len() <= LANES);
            // SAFETY: see `Words`; the bias loads read its 16 elements, and `store_codes_256`'s
            // lanes and bytes were checked above.
            unsafe {
                let shift = _mm_cvtsi32_si128(divider.shift as i32);
                let inverse = _mm256_set1_epi32(divider.inverse as i32);
                let divide = |y| {
                    let q = _mm256_mullo_epi32(_mm256_srl_epi32(y, shift), inverse);
                    _mm256_sra_epi32(_mm256_sll_epi32(q, shift), shift)
                };
                let bias = bias.as_ptr();
                let acc = [
                    _mm256_add_epi32(divide(y.0[0]), _mm256_loadu_si256(bias.cast())),
                    _mm256_add_epi32(divide(y.0[1]), _mm256_loadu_si256(bias.add(8).cast())),
                ];
                store_codes_256(acc, out.rq, out.lane, out.relu, dst.as_mut_ptr(), dst.len())
            }
        }
    }

    /// SAFETY (caller): the CPU has AVX2, and `PairProducts::run`'s length checks passed.
    #[target_feature(enable = "avx2")]
    pub unsafe fn pair_products_avx2(p: &mut PairProducts) {
        for j in (0..p.cp).step_by(LANES) {
            for t in (0..p.tiles).step_by(PRODUCT_ROWS) {
                // SAFETY: this function's contract; each `tile` stays inside tiles
                // `t..p.tiles` and outputs `j..j + LANES`, which the checked lengths contain.
                unsafe {
                    match p.tiles - t {
                        1 => tile::<1>(p, t, j),
                        2 => tile::<2>(p, t, j),
                        3 => tile::<3>(p, t, j),
                        4 => tile::<4>(p, t, j),
                        5 => tile::<5>(p, t, j),
                        _ => tile::<PRODUCT_ROWS>(p, t, j),
                    }
                }
            }
        }
    }

    /// Tiles `t0..t0 + ROWS` × outputs `j0..j0 + 16`: per channel pair, two weight vectors, and one
    /// broadcast and two `vpmaddwd` per row (a run's last rows get a tile of their own size: a
    /// whole tile there would waste up to 5/6 of its products).
    #[target_feature(enable = "avx2")]
    #[inline]
    unsafe fn tile<const ROWS: usize>(p: &mut PairProducts, t0: usize, j0: usize) {
        // SAFETY: this function's contract, which its caller keeps: the CPU has AVX2,
        // `t0 + ROWS ≤ tiles`, and `k < kp`, `j0 + 16 ≤ cp` stay inside `v`, `u` and `m`.
        unsafe {
            let rows: [*const i32; ROWS] =
                std::array::from_fn(|i| p.v.as_ptr().add((t0 + i) * p.kp));
            let mut acc = [[_mm256_setzero_si256(); 2]; ROWS];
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
            for (i, row) in acc.iter().enumerate() {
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

    /// Bit for bit the direct (scalar) convolution, on every ISA this CPU has: each algorithm (the
    /// 3×3 one the noise weights' sums admit), odd and even sizes, more tiles than a run holds, views
    /// of wider tensors, outputs that do not fill a product tile, the GRU's widest reduction, with and
    /// without ReLU, whole and in bands.
    #[test]
    fn matches_the_direct_convolution_exactly() {
        use Algorithm::*;
        let cases = [
            ((3, 3), (1, 1, 4, 16), true, F4x4K3x3),
            ((3, 3), (5, 7, 20, 40), false, F4x4K3x3),
            ((3, 3), (9, 300, 64, 126), true, F4x4K3x3),
            ((3, 3), (7, 10, 112, 32), true, F4x4K3x3),
            ((3, 3), (4, 11, 256, 192), false, F4x4K3x3),
            ((3, 3), (8, 40, 128, 64), true, F4x4K3x3),
            ((3, 3), (3, 5, 480, 32), false, F3x3K3x3),
            ((1, 5), (3, 7, 24, 32), true, F4K1x5),
            ((1, 5), (2, 150, 384, 128), false, F4K1x5),
            ((5, 1), (7, 3, 8, 48), false, F4K5x1),
            ((5, 1), (9, 13, 384, 256), true, F4K5x1),
            ((1, 1), (3, 9, 648, 256), false, Pointwise),
            ((1, 1), (5, 7, 256, 40), true, Pointwise),
        ];
        for (seed, &((kh, kw), (h, w, cin, cout), relu, algorithm)) in cases.iter().enumerate() {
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
            assert_eq!(q.w.algorithm, algorithm, "{shape:?}");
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
        let (il, ol) = (Layout::dense(3, 9, 24), Layout::dense(3, 9, 64));
        let input: Vec<u8> = (0..il.span()).map(|i| (i * 73 % 256) as u8).collect();
        let direct = transformed_matches_direct(&both, &input, il, ol);
        assert!(direct.iter().any(|&c| c != direct[0]), "varied outputs");
    }

    /// Runs `conv`'s transformed form on every ISA against the direct (scalar) convolution, whole,
    /// without ReLU, and returns the direct output.
    fn transformed_matches_direct(
        conv: &PackedConv<u8>,
        input: &[u8],
        il: Layout,
        ol: Layout,
    ) -> Vec<u8> {
        let (weights, stage) = (conv.weights(), conv.weights().stage);
        let mut direct = vec![0u8; ol.span()];
        conv2d(IsaToken::SCALAR, weights, input, il, &mut direct, ol, false);
        let q = QConv {
            w: stage.winograd().expect("a transformed form"),
            bias: weights.bias,
            requant: stage.requant(),
        };
        for isa in IsaToken::available() {
            let mut fast = vec![0u8; ol.span()];
            let mut scratch = vec![0i32; SCRATCH];
            qwinograd_conv2d(
                isa,
                q,
                input,
                il,
                &mut fast,
                ol,
                0..ol.h,
                false,
                &mut scratch,
            );
            assert_eq!(fast, direct, "{isa:?}");
        }
        direct
    }

    /// Each shape gets the algorithm with the fewest products whose sums the divider recovers: with
    /// every weight at ±127 (the worst case) the widths below; weights a fifth as large admit five
    /// times the channels; the zero points decide which end of the codes makes the extreme.
    #[test]
    fn each_shape_gets_the_largest_exact_algorithm() {
        let algorithm = |kh, kw, cin, weight: i8, zero| {
            let shape = ConvShape::new(16, cin, kh, kw, 1, kh / 2, kw / 2);
            let wq = vec![weight; 16 * cin * kh * kw];
            QWinograd::new(&shape, &wq, &vec![zero; cin]).map(|w| w.algorithm)
        };
        for (weight, zero) in [(127, 0), (-127, 0), (127, 255), (-127, 255)] {
            assert_eq!(
                algorithm(3, 3, 112, weight, zero),
                Some(Algorithm::F4x4K3x3)
            );
            assert_eq!(
                algorithm(3, 3, 116, weight, zero),
                Some(Algorithm::F3x3K3x3)
            );
            assert_eq!(
                algorithm(3, 3, 1840, weight, zero),
                Some(Algorithm::F3x3K3x3)
            );
            assert_eq!(algorithm(3, 3, 1844, weight, zero), None);
            assert_eq!(algorithm(1, 5, 1656, weight, zero), Some(Algorithm::F4K1x5));
            assert_eq!(algorithm(5, 1, 1656, weight, zero), Some(Algorithm::F4K5x1));
            assert_eq!(algorithm(1, 5, 1660, weight, zero), None);
        }
        assert_eq!(algorithm(3, 3, 560, 25, 0), Some(Algorithm::F4x4K3x3));
        assert_eq!(algorithm(3, 3, 600, 25, 0), Some(Algorithm::F3x3K3x3));
        // Zero points mid-range halve the extremes.
        assert_eq!(algorithm(3, 3, 224, 127, 128), Some(Algorithm::F4x4K3x3));
        assert_eq!(algorithm(1, 1, 4096, 127, 255), Some(Algorithm::Pointwise));
        assert_eq!(algorithm(5, 5, 16, 1, 0), None);
    }

    /// F(4×4, 3×3) on sums one code step inside its divider's range (|q| < 2²⁵), both signs: the
    /// interior outputs sum 255 · 131586 = 2²⁵ − 2, which one more unit of weight would put out of
    /// range (and then the layer takes F(3×3, 3×3)). The outputs are requantized into the codes'
    /// middle, so a sum recovered wrongly (wrapped by 2²⁶) would show.
    #[test]
    fn sums_at_the_edge_of_the_dividers_range_stay_exact() {
        let (cin, cout) = (116, 16);
        let shape = ConvShape::new(cout, cin, 3, 3, 1, 1, 1);
        let filter: Vec<i8> = (0..cin * 9)
            .map(|k| if k < 42 { 127 } else { 126 })
            .collect();
        let wq = filter.repeat(cout);
        assert_eq!(
            filter.iter().map(|&w| i64::from(w)).sum::<i64>() * 255,
            (1 << 25) - 2
        );
        for (zero, code, out_zero) in [(0, 255u8, 0), (255, 0, 200)] {
            let zeros = vec![zero; cin];
            let out_q = [Quant {
                scale: 1.0,
                zero: out_zero,
            }];
            let w_scale = vec![3e-6; cout];
            let conv = PackedConv::pack_quantized(shape, &wq, &w_scale, &[0; 16], &zeros, &out_q)
                .expect("packs");
            let w = conv.weights().stage.winograd().expect("a transformed form");
            assert_eq!(w.algorithm, Algorithm::F4x4K3x3);
            let (il, ol) = (Layout::dense(6, 7, cin), Layout::dense(6, 7, cout));
            let direct = transformed_matches_direct(&conv, &vec![code; il.span()], il, ol);
            assert!(
                direct.iter().all(|&c| (20..=235).contains(&c)),
                "zero point {zero}: {direct:?}"
            );
        }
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

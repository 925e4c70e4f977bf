//! Convolutions computed as dot products and written as reals, for the two layers whose outputs must
//! keep full precision in every profile: the strip correlations (their weights, the pooled keys, are
//! made per frame, and V0 sums them) and the flow head's last layer (the flow increment). Both have few
//! outputs per pixel, so dot products over each kernel row's contiguous run cost little.

use super::dot::dot;
use super::element::{Element, Quant};
use super::isa::IsaToken;
use super::layout::Layout;
use super::qdot::dot_u8;
use super::shape::ConvShape;
use half::f16;
use rayon::prelude::*;

/// Weights `[cout][kh][kw][cin]` (channels innermost, matching a run of input pixels), each output
/// channel's weights stored with its own quantization.
#[derive(Clone, Copy, Debug)]
pub struct DotConv<'a, T> {
    pub shape: ConvShape,
    pub weights: &'a [T],
    pub weight_q: &'a [Quant],
    pub bias: Option<&'a [f32]>,
}

/// A `DotConv` owning its weights (the flow head's last layer).
#[derive(Clone, Debug)]
pub struct PackedDot<T> {
    pub shape: ConvShape,
    pub weights: Vec<T>,
    pub weight_q: Vec<Quant>,
    pub bias: Vec<f32>,
}

impl<T> PackedDot<T> {
    pub fn view(&self) -> DotConv<'_, T> {
        DotConv {
            shape: self.shape,
            weights: &self.weights,
            weight_q: &self.weight_q,
            bias: Some(&self.bias),
        }
    }
}

/// Reorders PyTorch weights `[cout][cin][kh][kw]` to `[cout][kh][kw][cin]`.
pub fn channels_last<W: Copy + Default>(shape: &ConvShape, weight: &[W]) -> Vec<W> {
    let (cin, taps) = (shape.cin, shape.taps());
    let mut out = vec![W::default(); weight.len()];
    for (o, filter) in weight.chunks_exact(cin * taps).enumerate() {
        for (i, plane) in filter.chunks_exact(taps).enumerate() {
            for (t, &v) in plane.iter().enumerate() {
                out[(o * taps + t) * cin + i] = v;
            }
        }
    }
    out
}

/// A stored type the dot-product kernels run on: how it computes a real dot product and how it
/// stores a row of reals.
pub trait DotElement: Element {
    /// The real dot product of two vectors stored with quantizations `qa` and `qb`.
    fn dot_real(isa: IsaToken, a: &[Self], qa: Quant, b: &[Self], qb: Quant) -> f32;
    /// How this type stores values in `[lo, hi]` (identity for floats).
    fn quant_for(lo: f32, hi: f32) -> Quant;
}

macro_rules! float_dot_element {
    ($t:ty) => {
        impl DotElement for $t {
            fn dot_real(isa: IsaToken, a: &[Self], _: Quant, b: &[Self], _: Quant) -> f32 {
                dot(isa, a, b)
            }
            fn quant_for(_: f32, _: f32) -> Quant {
                Quant::IDENTITY
            }
        }
    };
}
float_dot_element!(f32);
float_dot_element!(f16);

impl DotElement for u8 {
    fn dot_real(isa: IsaToken, a: &[u8], qa: Quant, b: &[u8], qb: Quant) -> f32 {
        dot_u8(isa, a, qa.zero, b, qb.zero) as f32 * (qa.scale * qb.scale)
    }
    fn quant_for(lo: f32, hi: f32) -> Quant {
        Quant::covering(lo, hi)
    }
}

/// Stores `rows` (`count` rows of reals) as `T`, each row with the quantization covering its values.
pub fn encode_rows<T: DotElement>(rows: &[f32], len: usize, out: &mut [T], q: &mut [Quant]) {
    for ((row, dst), q) in rows.chunks_exact(len).zip(out.chunks_exact_mut(len)).zip(q) {
        let lo = row.iter().fold(0f32, |m, &v| m.min(v));
        let hi = row.iter().fold(0f32, |m, &v| m.max(v));
        *q = T::quant_for(lo, hi);
        for (d, &v) in dst.iter_mut().zip(row) {
            *d = T::encode(v, *q);
        }
    }
}

/// `out = conv(input) + bias` in f32 (no activation), zero padding. Kernels wider than one column read
/// runs of neighbouring pixels, so their input view must be dense.
pub fn dot_conv<T: DotElement>(
    isa: IsaToken,
    conv: DotConv<T>,
    input: &[T],
    il: Layout,
    out: &mut [f32],
    ol: Layout,
) {
    let s = conv.shape;
    assert!(
        (s.kw == 1 || il.stride == il.c) && il.c == s.cin && ol.c == s.cout,
        "dot_conv views"
    );
    assert_eq!((ol.h, ol.w), s.output_size(il.h, il.w), "output size");
    assert!(input.len() >= il.span() && out.len() >= ol.span());
    assert!(conv.weights.len() >= s.cout * s.taps() * s.cin && conv.weight_q.len() >= s.cout);
    let row_len = ol.w * ol.stride;
    out[..ol.h * row_len]
        .par_chunks_mut(row_len)
        .enumerate()
        .for_each(|(oy, row)| {
            for ox in 0..ol.w {
                let x0 = (ox * s.stride) as isize - s.pad_w as isize;
                let kx0 = (-x0).max(0) as usize;
                let kx1 = ((il.w as isize - x0).max(0) as usize).min(s.kw);
                let px = &mut row[ox * ol.stride + ol.offset..][..s.cout];
                for (o, v) in px.iter_mut().enumerate() {
                    let mut acc = conv.bias.map_or(0.0, |b| b[o]);
                    for ky in 0..s.kh {
                        let iy = (oy * s.stride + ky) as isize - s.pad_h as isize;
                        if iy < 0 || iy >= il.h as isize || kx0 >= kx1 {
                            continue;
                        }
                        let a = il.at(iy as usize, (x0 + kx0 as isize) as usize);
                        let b = ((o * s.kh + ky) * s.kw + kx0) * s.cin;
                        let len = (kx1 - kx0) * s.cin;
                        acc += T::dot_real(
                            isa,
                            &input[a..a + len],
                            il.q,
                            &conv.weights[b..b + len],
                            conv.weight_q[o],
                        );
                    }
                    *v = acc;
                }
            }
        });
}

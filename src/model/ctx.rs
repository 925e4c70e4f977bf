//! What the network's stages share: the feature width and the per-frame context.

use super::quant::{decoded, Observer};
use crate::kernels::{Element, IsaToken, Layout, Quant};
use crate::yuv::Coefficients;

/// Channels of the feature encoder's output: the correlations' vector length and the strip
/// correlation's query and key width.
pub const FEATURES: usize = 256;

/// What every step of one frame shares: the instruction set, how YUV input becomes RGB, whether the
/// run was asked to stop (checked before each refinement iteration), and an observer of the
/// quantization points (calibration for `csflow quantize`, error reports; none in normal runs).
pub struct Ctx<'a> {
    pub isa: IsaToken,
    pub yuv: Coefficients,
    pub cancelled: &'a (dyn Fn() -> bool + Sync),
    pub observer: Option<&'a dyn Observer>,
}

impl Ctx<'_> {
    #[inline]
    pub fn observe<T: Element>(&self, name: &str, data: &[T], l: Layout) {
        if let Some(o) = self.observer {
            o.record(name, &decoded(data, l), 1);
        }
    }

    /// `observe` for a point quantized per channel; `q` holds each channel's quantization.
    #[inline]
    pub fn observe_channels<T: Element>(&self, name: &str, data: &[T], l: Layout, q: &[Quant]) {
        if let Some(o) = self.observer {
            let values: Vec<f32> = (0..l.pixels())
                .flat_map(|p| {
                    let px = &data[p * l.stride + l.offset..][..l.c];
                    px.iter().zip(q).map(|(v, q)| v.decode(*q))
                })
                .collect();
            o.record(name, &values, l.c);
        }
    }
}

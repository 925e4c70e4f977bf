//! What the network's stages share: the feature width and the per-frame context.

use super::quant::{decoded, Observer};
use crate::arena::Carver;
use crate::kernels::conv::{ConvElement, ConvWeights};
use crate::kernels::winograd::{self, winograd_conv2d};
use crate::kernels::{conv2d, Element, Isa, IsaToken, Layout, Quant};
use crate::profile::{Stage, StageClock};
use crate::yuv::Coefficients;
use std::sync::{Mutex, PoisonError};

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
    /// Per-stage timing, when the session was asked for it.
    pub clock: Option<&'a StageClock>,
    /// The fast convolutions' scratch (none for int8). Convolutions run one at a time, each using all
    /// the workers inside, so one convolution holds it at a time; the lock is never contended.
    pub kernel_scratch: Option<&'a Mutex<&'a mut [f32]>>,
}

impl Ctx<'_> {
    /// Runs `work` as part of `stage` (timed when stage timing is on).
    #[inline]
    pub fn stage<R>(&self, stage: Stage, work: impl FnOnce() -> R) -> R {
        match self.clock {
            Some(clock) => clock.time(stage, work),
            None => work(),
        }
    }

    /// Counts `macs` multiply-accumulates towards the stage running now (when timing).
    #[inline]
    pub fn count_macs(&self, macs: usize) {
        if let Some(clock) = self.clock {
            clock.add_macs(macs as u64);
        }
    }

    /// `kernels::conv2d` on this frame's instruction set, its work counted towards the stage. The
    /// scalar path is the reference and runs the direct convolution; the others run a Winograd
    /// form where the convolution has one.
    #[inline]
    pub fn conv2d<T: ConvElement>(
        &self,
        conv: ConvWeights<T>,
        input: &[T],
        il: Layout,
        out: &mut [T],
        ol: Layout,
        relu: bool,
    ) {
        let s = conv.shape;
        self.count_macs(ol.pixels() * s.cout * s.cin * s.taps());
        if let (Some(w), Some(scratch), false) = (
            conv.winograd,
            self.kernel_scratch,
            self.isa.isa() == Isa::Scalar,
        ) {
            let mut words = scratch.lock().unwrap_or_else(PoisonError::into_inner);
            let scratch = Carver::new(&mut words).take::<f32>(winograd::SCRATCH);
            return winograd_conv2d(self.isa, w, input, il, out, ol, relu, scratch);
        }
        conv2d(self.isa, conv, input, il, out, ol, relu);
    }

    /// Shows the point `name` (view `l` of `data`) to the observer, which may round it to its own
    /// quantization (an f32 run simulating int8 at chosen points).
    #[inline]
    pub fn observe<T: Element>(&self, name: &str, data: &mut [T], l: Layout) {
        if let Some(o) = self.observer {
            o.record(name, &decoded(data, l), 1);
            if let Some(q) = o.simulated(name) {
                round_to(data, l, &[l.q], &q);
            }
        }
    }

    /// `observe` for a point quantized per channel; `q` holds each channel's quantization.
    #[inline]
    pub fn observe_channels<T: Element>(&self, name: &str, data: &mut [T], l: Layout, q: &[Quant]) {
        if let Some(o) = self.observer {
            let values: Vec<f32> = (0..l.pixels())
                .flat_map(|p| {
                    let px = &data[p * l.stride + l.offset..][..l.c];
                    px.iter().zip(q).map(|(v, q)| v.decode(*q))
                })
                .collect();
            o.record(name, &values, l.c);
            if let Some(target) = o.simulated(name) {
                round_to(data, l, q, &target);
            }
        }
    }
}

/// Rounds every value of view `l` of `data` (stored with `stored`, one quantization or one per channel)
/// to the nearest code of `target` (likewise), as the int8 profile would store it.
fn round_to<T: Element>(data: &mut [T], l: Layout, stored: &[Quant], target: &[Quant]) {
    let pick = |q: &[Quant], k: usize| q[if q.len() == 1 { 0 } else { k }];
    for p in 0..l.pixels() {
        for (k, v) in data[p * l.stride + l.offset..][..l.c]
            .iter_mut()
            .enumerate()
        {
            let (s, t) = (pick(stored, k), pick(target, k));
            *v = T::encode(u8::encode(v.decode(s), t).decode(t), s);
        }
    }
}

//! What the network's stages share: the feature width and the per-frame context.

use super::quant::{decoded, Observer};
use crate::arena::Carver;
use crate::kernels::conv::{ConvElement, ConvWeights};
use crate::kernels::winograd;
use crate::kernels::{conv2d_rows, Element, IsaToken, Layout, Quant};
use crate::profile::{Stage, StageClock};
use crate::yuv::Coefficients;
use rayon::prelude::*;
use std::ops::Range;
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
    /// The transformed convolutions' scratch. Convolutions run one at a time, each using all the
    /// workers inside, so one convolution holds it at a time; the lock is never contended.
    pub kernel_scratch: &'a Mutex<&'a mut [f32]>,
}

impl Ctx<'_> {
    /// Runs `work` as part of `stage` (timed when stage timing is on).
    #[inline]
    pub fn stage<R>(&self, stage: Stage, work: impl FnOnce() -> R) -> R {
        self.stage_band(stage, true, work)
    }

    /// `stage` for one band of a stage that runs a band at a time, the `first` counting as its call.
    #[inline]
    pub fn stage_band<R>(&self, stage: Stage, first: bool, work: impl FnOnce() -> R) -> R {
        match self.clock {
            Some(clock) => clock.time_band(stage, first, work),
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
    /// form where the convolution has one that the ISA runs faster (`ConvElement::runs_transformed`).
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
        self.conv2d_rows(conv, input, il, out, ol, 0..ol.h, relu);
    }

    /// `conv2d` for output rows `rows` only, written to `out` from its start (`kernels::conv2d_rows`).
    #[allow(clippy::too_many_arguments)]
    pub fn conv2d_rows<T: ConvElement>(
        &self,
        conv: ConvWeights<T>,
        input: &[T],
        il: Layout,
        out: &mut [T],
        ol: Layout,
        rows: Range<usize>,
        relu: bool,
    ) {
        let s = conv.shape;
        self.count_macs(rows.len() * ol.w * s.cout * s.cin * s.taps());
        if T::runs_transformed(&conv, self.isa.isa()) {
            let mut words = self
                .kernel_scratch
                .lock()
                .unwrap_or_else(PoisonError::into_inner);
            let scratch = Carver::new(&mut words).take::<T::Scratch>(winograd::SCRATCH);
            return T::run_transformed(self.isa, conv, input, il, out, ol, rows, relu, scratch);
        }
        conv2d_rows(self.isa, conv, input, il, out, ol, rows, relu);
    }

    /// A same-size, stride-1 convolution from view `il` of `data` into view `ol` of `data` itself
    /// (the first channels of the same pixels, when it has fewer outputs than inputs), with the same
    /// results as `conv2d` into another buffer: bands of output rows go to the two
    /// halves of `bands` in turn, and each band is copied back once the next one is computed, when
    /// no later output reads its input rows any more. Saves a whole tensor for two bands.
    pub fn conv2d_in_place<T: ConvElement>(
        &self,
        conv: ConvWeights<T>,
        data: &mut [T],
        il: Layout,
        ol: Layout,
        relu: bool,
        bands: &mut [T],
    ) {
        let s = conv.shape;
        assert!(
            s.stride == 1 && (il.h, il.w) == (ol.h, ol.w),
            "a same-size convolution"
        );
        assert!(
            il.is_dense() && ol.offset == 0 && ol.stride == il.stride,
            "one buffer, rows of the same length"
        );
        let row_len = ol.w * ol.stride;
        // Every band starts on a Winograd tile row, and spans at least the kernel's reach.
        let align = winograd::BAND_ALIGNMENT;
        let band_rows = bands.len() / (2 * row_len.max(1)) / align * align;
        assert!(band_rows >= s.pad_h.max(align), "band buffers too small");
        let (first, second) = bands.split_at_mut(band_rows * row_len);
        let slots = [first, second];
        let mut pending: Option<Range<usize>> = None;
        for (k, start) in (0..ol.h).step_by(band_rows).enumerate() {
            let rows = start..(start + band_rows).min(ol.h);
            self.conv2d_rows(conv, data, il, &mut *slots[k % 2], ol, rows.clone(), relu);
            if let Some(done) = pending.replace(rows) {
                copy_rows(&*slots[(k + 1) % 2], data, done, row_len);
            }
        }
        if let Some(done) = pending {
            let last = (ol.h - 1) / band_rows;
            copy_rows(&*slots[last % 2], data, done, row_len);
        }
    }

    /// Shows the point `name` (view `l` of `data`) to the observer, which may round it to its own
    /// quantization (an f32 run simulating int8 at chosen points).
    #[inline]
    pub fn observe<T: Element>(&self, name: &str, data: &mut [T], l: Layout) {
        self.observe_band(name, data, l, true);
    }

    /// `observe` for a point computed a band of pixels at a time (`l` the band): the observer sees
    /// the bands, in order, as one occurrence, which `first` starts.
    #[inline]
    pub fn observe_band<T: Element>(&self, name: &str, data: &mut [T], l: Layout, first: bool) {
        if let Some(o) = self.observer {
            let values = decoded(data, l);
            match first {
                true => o.record(name, &values, 1),
                false => o.record_more(name, &values, 1),
            }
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

#[cfg(test)]
impl<'a> Ctx<'a> {
    /// A context for unit tests: the default YUV conversion, no cancel, observer or timing.
    pub fn plain(isa: IsaToken, kernel_scratch: &'a Mutex<&'a mut [f32]>) -> Ctx<'a> {
        fn never() -> bool {
            false
        }
        Ctx {
            isa,
            yuv: Coefficients::of(crate::yuv::YuvEncoding::default()),
            cancelled: &never,
            observer: None,
            clock: None,
            kernel_scratch,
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

/// Output rows `rows` (held from the start of `band`) into their place in `data`.
pub fn copy_rows<T: Copy + Send + Sync>(
    band: &[T],
    data: &mut [T],
    rows: Range<usize>,
    row_len: usize,
) {
    data[rows.start * row_len..rows.end * row_len]
        .par_chunks_mut(row_len)
        .zip(band.par_chunks(row_len))
        .for_each(|(dst, src)| dst.copy_from_slice(src));
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kernels::noise;
    use crate::kernels::{ConvShape, PackedConv};

    /// In place, band by band, gives exactly what the convolution into another buffer gives, on
    /// every ISA (Winograd where the ISA runs it): heights that are and are not whole bands, bands
    /// of the minimum four rows, ReLU on and off.
    #[test]
    fn in_place_convolution_matches_the_plain_one_exactly() {
        let mut words = vec![0f32; winograd::SCRATCH];
        let kernel_scratch = Mutex::new(words.as_mut_slice());
        let cases = [
            (37, 23, 64, 16, true),
            (16, 9, 32, 4, false),
            (5, 40, 16, 4, true),
            (1, 3, 8, 4, false),
            (23, 6, 8, 8, false),
        ];
        for (seed, &(h, w, c, band_rows, relu)) in cases.iter().enumerate() {
            let seed = seed as u64;
            let shape = ConvShape::new(c, c, 3, 3, 1, 1, 1);
            let conv =
                PackedConv::<f32>::pack(shape, &noise(seed, c * c * 9), Some(&noise(seed + 1, c)));
            let l = Layout::dense(h, w, c);
            let input = noise(seed + 2, l.span());
            for isa in IsaToken::available() {
                let ctx = Ctx::plain(isa, &kernel_scratch);
                let mut plain = vec![0f32; l.span()];
                ctx.conv2d(conv.weights(), &input, l, &mut plain, l, relu);
                let mut data = input.clone();
                let mut bands = vec![f32::NAN; 2 * band_rows * w * c + 5];
                ctx.conv2d_in_place(conv.weights(), &mut data, l, l, relu, &mut bands);
                assert!(
                    data.iter()
                        .zip(&plain)
                        .all(|(a, b)| a.to_bits() == b.to_bits()),
                    "{isa}: {h}x{w}x{c}, bands of {band_rows} rows"
                );
            }
        }
    }
}

//! The motion encoder's first flow convolution (`convf1`, 7×7, 2 → 128 channels) reading the flow as
//! reals, for an int8 profile whose calibration keeps that layer out of int8: an int8 flow has a range
//! fixed at calibration (larger motions clip) and steps of 1/255 of it (0.5 px at full resolution for
//! the bundled model), and the sensitivity search found it the point that costs int8 the most on real
//! frames. The layer is small (98 weights per output), so it runs as a plain f32 loop over the outputs,
//! compiled for the ISA's vector width (`IsaToken::vectorised`): the same operations in the same order
//! on every ISA path, hence bit-identical results across them.

use super::build::{Builder, ConvSpec};
use crate::kernels::{ConvShape, Element, IsaToken, Layout, Quant};
use rayon::prelude::*;

pub struct RealFlowConv {
    shape: ConvShape,
    /// `[kh][kw][cin][cout]`: each tap's outputs contiguous, so the inner loop runs over outputs.
    weights: Vec<f32>,
    bias: Vec<f32>,
    /// The output's quantization per channel, as two arrays: a block's encoding then vectorises
    /// (from an array of `Quant` pairs it ran as scalar code, half the layer's time).
    out_scales: Vec<f32>,
    out_zeros: Vec<i32>,
}

impl RealFlowConv {
    /// `out_q`: the output's quantization, one per channel.
    pub fn load(b: &Builder, spec: &ConvSpec, out_q: Vec<Quant>) -> RealFlowConv {
        let (weight, bias) = b.folded(spec);
        let s = spec.shape;
        assert!(
            s.cout.is_multiple_of(BLOCK),
            "`{}` needs a multiple of {BLOCK} outputs",
            spec.name
        );
        let taps = s.taps();
        let mut weights = vec![0f32; weight.len()];
        for o in 0..s.cout {
            for i in 0..s.cin {
                for t in 0..taps {
                    weights[(t * s.cin + i) * s.cout + o] = weight[(o * s.cin + i) * taps + t];
                }
            }
        }
        RealFlowConv {
            shape: s,
            weights,
            bias,
            out_scales: out_q.iter().map(|q| q.scale).collect(),
            out_zeros: out_q.iter().map(|q| q.zero).collect(),
        }
    }

    /// `relu(conv(flow))` of the real flow (`h × w × cin`, dense), stored as `T` in view `ol`.
    pub fn run<T: Element + Send>(
        &self,
        isa: IsaToken,
        flow: &[f32],
        h: usize,
        w: usize,
        out: &mut [T],
        ol: Layout,
    ) {
        let (scales, zeros) = (&self.out_scales[..], &self.out_zeros[..]);
        let grid = (h, w);
        let store = |dst: &mut [T], acc: &[f32; BLOCK], first: usize| {
            let (scales, zeros) = (&scales[first..][..BLOCK], &zeros[first..][..BLOCK]);
            let mut codes = [T::default(); BLOCK];
            for (j, code) in codes.iter_mut().enumerate() {
                let q = Quant {
                    scale: scales[j],
                    zero: zeros[j],
                };
                *code = T::encode(acc[j].max(0.0), q);
            }
            dst.copy_from_slice(&codes);
        };
        by_rows(
            isa,
            &self.shape,
            &self.weights,
            Some(&self.bias),
            flow,
            grid,
            out,
            ol,
            store,
        );
    }
}

/// The flow's part of a GRU convolution (its two flow input channels, `hx` channels 382–383), computed
/// on the real flow and added to the convolution's int8 output, whose own weights for those channels
/// are zero: the GRU then sees the flow unclipped and unrounded; only the sum is rounded, to the output
/// point's step.
pub struct FlowTerm {
    shape: ConvShape,
    /// `[kh][kw][2][cout]`.
    weights: Vec<f32>,
}

impl FlowTerm {
    /// The flow channels `first..first + 2` of `weight` (`shape`, PyTorch order, BatchNorm folded).
    pub fn new(shape: ConvShape, weight: &[f32], first: usize) -> FlowTerm {
        let (cin, cout, taps) = (shape.cin, shape.cout, shape.taps());
        assert!(
            cout.is_multiple_of(BLOCK),
            "a flow term needs a multiple of {BLOCK} outputs"
        );
        let mut weights = vec![0f32; taps * 2 * cout];
        for o in 0..cout {
            for i in 0..2 {
                for t in 0..taps {
                    weights[(t * 2 + i) * cout + o] = weight[(o * cin + first + i) * taps + t];
                }
            }
        }
        // The term is a convolution of the two flow channels alone.
        FlowTerm {
            shape: ConvShape { cin: 2, ..shape },
            weights,
        }
    }

    /// Stacks terms of convolutions with the same geometry whose outputs are concatenated.
    pub fn concat(a: FlowTerm, b: FlowTerm) -> FlowTerm {
        let s = a.shape;
        let (ca, cb) = (s.cout, b.shape.cout);
        let mut weights = Vec::with_capacity(a.weights.len() + b.weights.len());
        for (wa, wb) in a.weights.chunks_exact(ca).zip(b.weights.chunks_exact(cb)) {
            weights.extend_from_slice(wa);
            weights.extend_from_slice(wb);
        }
        FlowTerm {
            shape: ConvShape { cout: ca + cb, ..s },
            weights,
        }
    }

    /// Adds the term of the real flow (`h × w × 2`, dense) to the values in view `ol` of `out`.
    pub fn add_to<T: Element + Send>(
        &self,
        isa: IsaToken,
        flow: &[f32],
        h: usize,
        w: usize,
        out: &mut [T],
        ol: Layout,
    ) {
        let q = ol.q;
        let add = |dst: &mut [T], acc: &[f32; BLOCK], _| {
            let mut sums = [T::default(); BLOCK];
            for ((sum, d), &a) in sums.iter_mut().zip(&*dst).zip(acc) {
                *sum = T::encode(d.decode(q) + a, q);
            }
            dst.copy_from_slice(&sums);
        };
        by_rows(
            isa,
            &self.shape,
            &self.weights,
            None,
            flow,
            (h, w),
            out,
            ol,
            add,
        );
    }
}

/// A real-flow convolution row by row in parallel, compiled for the ISA: each pixel's sums start from
/// `start` (zero when `None`) and go to `store` a block at a time, with the block's output elements and
/// first channel (a store encodes into a local array first: through the output's bytes, which may
/// alias anything, LLVM would reload the closure's state per element and keep the loop scalar).
#[allow(clippy::too_many_arguments)]
fn by_rows<T: Element + Send>(
    isa: IsaToken,
    s: &ConvShape,
    weights: &[f32],
    start: Option<&[f32]>,
    flow: &[f32],
    (h, w): (usize, usize),
    out: &mut [T],
    ol: Layout,
    store: impl Fn(&mut [T], &[f32; BLOCK], usize) + Sync,
) {
    let cout = s.cout;
    out[..ol.span()]
        .par_chunks_mut(w * ol.stride)
        .enumerate()
        .for_each(|(y, row)| {
            isa.vectorised(
                #[inline(always)]
                |_| {
                    for x in 0..w {
                        let dst = &mut row[x * ol.stride + ol.offset..][..cout];
                        for (b, dst) in dst.chunks_exact_mut(BLOCK).enumerate() {
                            let mut acc = [0f32; BLOCK];
                            if let Some(start) = start {
                                acc.copy_from_slice(&start[b * BLOCK..][..BLOCK]);
                            }
                            accumulate(s, weights, flow, (h, w), (y, x), b * BLOCK, &mut acc);
                            store(dst, &acc, b * BLOCK);
                        }
                    }
                },
            )
        });
}

/// Outputs summed together: a fixed number, so that their sums stay in vector registers through all
/// the taps (the layers' output counts are multiples of it).
const BLOCK: usize = 64;

/// `acc[o] += Σ_taps weights[tap][first + o] · flow[pixel + tap]` at output pixel `(y, x)` of an
/// `h × w` flow with `s.cin` channels, `weights` laid out `[kh][kw][cin][s.cout]` (taps outside the
/// flow read zero).
#[inline(always)]
fn accumulate(
    s: &ConvShape,
    weights: &[f32],
    flow: &[f32],
    (h, w): (usize, usize),
    (y, x): (usize, usize),
    first: usize,
    acc: &mut [f32; BLOCK],
) {
    let (cin, cout) = (s.cin, s.cout);
    for ky in 0..s.kh {
        let sy = y as isize + ky as isize - s.pad_h as isize;
        if sy < 0 || sy >= h as isize {
            continue;
        }
        for kx in 0..s.kw {
            let sx = x as isize + kx as isize - s.pad_w as isize;
            if sx < 0 || sx >= w as isize {
                continue;
            }
            let px = &flow[(sy as usize * w + sx as usize) * cin..][..cin];
            let tap = &weights[(ky * s.kw + kx) * cin * cout..][..cin * cout];
            for (v, wc) in px.iter().zip(tap.chunks_exact(cout)) {
                let wc = &wc[first..first + BLOCK];
                for (a, wo) in acc.iter_mut().zip(wc) {
                    *a += v * wo;
                }
            }
        }
    }
}

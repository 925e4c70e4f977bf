//! The motion encoder's first flow convolution (`convf1`, 7×7, 2 → 128 channels) reading the flow as
//! reals, for an int8 profile whose calibration keeps that layer out of int8: an int8 flow has a range
//! fixed at calibration (larger motions clip) and steps of 1/255 of it (0.5 px at full resolution for
//! the bundled model), and the sensitivity search found it the point that costs int8 the most on real
//! frames. The layer is small (98 weights per output), so it runs as a plain f32 loop: the same code on
//! every ISA path, hence bit-identical results across them.

use super::build::{Builder, ConvSpec};
use crate::kernels::{ConvShape, Element, Layout, Quant};
use rayon::prelude::*;

/// Outputs per pixel the layer may have (a stack buffer: running a frame allocates nothing).
const MAX_OUTPUTS: usize = 128;

pub struct RealFlowConv {
    shape: ConvShape,
    /// `[kh][kw][cin][cout]`: each tap's outputs contiguous, so the inner loop runs over outputs.
    weights: Vec<f32>,
    bias: Vec<f32>,
    pub out_q: Quant,
}

impl RealFlowConv {
    pub fn load(b: &Builder, spec: &ConvSpec, out_q: Quant) -> RealFlowConv {
        let (weight, bias) = b.folded(spec);
        let s = spec.shape;
        assert!(
            s.cout <= MAX_OUTPUTS,
            "`{}` has too many outputs",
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
            out_q,
        }
    }

    /// `relu(conv(flow))` of the real flow (`h × w × cin`, dense), stored as `T` in view `ol`.
    pub fn run<T: Element + Send>(
        &self,
        flow: &[f32],
        h: usize,
        w: usize,
        out: &mut [T],
        ol: Layout,
    ) {
        let s = self.shape;
        let (cin, cout) = (s.cin, s.cout);
        out[..ol.span()]
            .par_chunks_mut(w * ol.stride)
            .enumerate()
            .for_each(|(y, row)| {
                let mut full = [0f32; MAX_OUTPUTS];
                let acc = &mut full[..cout];
                for x in 0..w {
                    acc.copy_from_slice(&self.bias);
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
                            let tap = &self.weights[(ky * s.kw + kx) * cin * cout..][..cin * cout];
                            for (v, wc) in px.iter().zip(tap.chunks_exact(cout)) {
                                for (a, wo) in acc.iter_mut().zip(wc) {
                                    *a += v * wo;
                                }
                            }
                        }
                    }
                    let dst = &mut row[x * ol.stride + ol.offset..][..cout];
                    for (d, a) in dst.iter_mut().zip(acc.iter()) {
                        *d = T::encode(a.max(0.0), self.out_q);
                    }
                }
            });
    }
}

//! Convex upsampling ×8 (RAFT's `upsample_flow`): each full-resolution pixel is a softmax-weighted
//! combination of the 3×3 low-resolution neighbours' flow (zero outside the grid), scaled by 8.

use crate::kernels::{fastmath, Element, Quant};
use rayon::prelude::*;
use std::ops::Range;

/// The part of the padded full-resolution grid that is written out: padded pixel `(top + Y, left + X)`
/// goes to output row `Y`, column `X`.
#[derive(Clone, Copy, Debug)]
pub struct Crop {
    pub top: usize,
    pub left: usize,
    pub height: usize,
    pub width: usize,
}

/// Mask channel `64·k + 8·i + j` weights neighbour `k = 3·ky + kx` for sub-pixel `(i, j)`.
/// `flow` is `h·w × 2`; `mask` holds grid rows `rows` only, `w × 576` each (quantized by `mask_q`), and
/// only the output rows they cover are written: the mask is made and used a band at a time. `out` rows
/// are `out_stride` floats of interleaved (u, v).
#[allow(clippy::too_many_arguments)]
pub fn convex_upsample<T: Element>(
    flow: &[f32],
    mask: &[T],
    mask_q: Quant,
    grid: (usize, usize),
    rows: Range<usize>,
    crop: Crop,
    out: &mut [f32],
    out_stride: usize,
) {
    let (h, w) = grid;
    // Output rows whose padded row `row + top` lies in grid rows `rows`.
    let first = (8 * rows.start).saturating_sub(crop.top).min(crop.height);
    let end = (8 * rows.end).saturating_sub(crop.top).min(crop.height);
    if first == end {
        return;
    }
    let band = &mut out[first * out_stride..(end - 1) * out_stride + 2 * crop.width];
    band.par_chunks_mut(out_stride)
        .enumerate()
        .for_each(|(k, dst)| {
            let py = first + k + crop.top;
            let (y, i) = (py / 8, py % 8);
            for (col, uv) in dst[..2 * crop.width].chunks_exact_mut(2).enumerate() {
                let px = col + crop.left;
                let (x, j) = (px / 8, px % 8);
                let logits = &mask[((y - rows.start) * w + x) * 576 + 8 * i + j..];
                let logit = |k: usize| logits[64 * k].decode(mask_q);
                let max = (0..9).map(logit).fold(f32::NEG_INFINITY, f32::max);
                let mut weights = [0f32; 9];
                let mut total = 0.0;
                for (k, wk) in weights.iter_mut().enumerate() {
                    *wk = fastmath::exp(logit(k) - max);
                    total += *wk;
                }
                let mut acc = [0f32; 2];
                for (k, wk) in weights.iter().enumerate() {
                    let (ny, nx) = ((y + k / 3) as isize - 1, (x + k % 3) as isize - 1);
                    if ny < 0 || nx < 0 || ny as usize >= h || nx as usize >= w {
                        continue;
                    }
                    let f = &flow[(ny as usize * w + nx as usize) * 2..];
                    let weight = wk / total;
                    acc[0] += weight * (8.0 * f[0]);
                    acc[1] += weight * (8.0 * f[1]);
                }
                uv.copy_from_slice(&acc);
            }
        });
}

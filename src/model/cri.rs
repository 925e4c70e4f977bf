//! Correlation Regression Initialisation (CRI, the paper's section III-C): the initial flow V0.
//!
//! The official code applies its softmax along an axis of length 1, so every weight is exactly 1 and V0
//! is a plain sum of strip correlations: `u0(p) = Σ_y2 Sh[p][y2]`, `v0(p) = Σ_x2 Sw[p][x2]`, in 1/8-scale
//! pixels. Queries and keys are post-ReLU, so V0 ≥ 0.

use rayon::prelude::*;

/// Writes V0 (`h·w × 2`, x then y) from the level-0 strips (`sw`: `h·w × w`, `sh`: `h·w × h`).
pub fn initial_flow(sw: &[f32], sh: &[f32], h: usize, w: usize, v0: &mut [f32]) {
    v0[..2 * h * w]
        .par_chunks_mut(2)
        .enumerate()
        .for_each(|(p, uv)| {
            let sum = |s: &[f32]| s.iter().map(|&v| v as f64).sum::<f64>() as f32;
            uv[0] = sum(&sh[p * h..(p + 1) * h]);
            uv[1] = sum(&sw[p * w..(p + 1) * w]);
        });
}

//! Warm start of a video stream (spec §3.10): the previous pair's final 1/8-resolution flow, moved
//! forward along itself onto the new frame's grid, is where the next pair's iterations begin.

use rayon::prelude::*;

/// How the projected previous flow combines with CRI's initial flow V0.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum WarmStart {
    /// No warm start: every pair starts from V0, as a pair run does.
    #[default]
    Off,
    /// The official scheme: coords1 = coords0 + previous + V0.
    AddToInitial,
    /// coords1 = coords0 + previous (V0 unused).
    ReplaceInitial,
}

/// Forward splatting of `previous` (`h·w × 2`, interleaved u, v) along itself: each cell's flow is
/// spread bilinearly around the point it moves to, and each target cell takes the weighted mean of
/// what landed on it. Cells nothing lands on (disocclusions, borders) keep the flow they had, the
/// motion of whatever was there before. `weights` is `h·w` scratch.
pub fn forward_project(previous: &[f32], h: usize, w: usize, out: &mut [f32], weights: &mut [f32]) {
    let n = h * w;
    let (out, weights) = (&mut out[..2 * n], &mut weights[..n]);
    out.fill(0.0);
    weights.fill(0.0);
    // Sequential: a scatter, and the grid is small (h·w ≤ 8,000 cells at 1024×440).
    for (p, f) in previous[..2 * n].chunks_exact(2).enumerate() {
        let (x, y) = ((p % w) as f32 + f[0], (p / w) as f32 + f[1]);
        if !(x > -1.0 && y > -1.0 && x < w as f32 && y < h as f32) {
            continue;
        }
        let (x0, y0) = (x.floor(), y.floor());
        let (ax, ay) = (x - x0, y - y0);
        for (dy, wy) in [(0, 1.0 - ay), (1, ay)] {
            for (dx, wx) in [(0, 1.0 - ax), (1, ax)] {
                let (tx, ty) = (x0 as i64 + dx, y0 as i64 + dy);
                let weight = wx * wy;
                if tx < 0 || ty < 0 || tx >= w as i64 || ty >= h as i64 || weight <= 0.0 {
                    continue;
                }
                let q = ty as usize * w + tx as usize;
                weights[q] += weight;
                out[2 * q] += weight * f[0];
                out[2 * q + 1] += weight * f[1];
            }
        }
    }
    out.par_chunks_mut(2)
        .zip(weights.par_iter())
        .zip(previous.par_chunks(2))
        .for_each(|((o, &wsum), prev)| {
            if wsum > 1e-3 {
                o[0] /= wsum;
                o[1] /= wsum;
            } else {
                o.copy_from_slice(prev);
            }
        });
}

/// The iterations' starting coordinates from the projected previous flow `warm` and V0.
pub fn start(coords: &mut [f32], w: usize, warm: &[f32], v0: &[f32], mode: WarmStart) {
    coords
        .par_chunks_mut(2)
        .zip(warm.par_chunks(2).zip(v0.par_chunks(2)))
        .enumerate()
        .for_each(|(p, (c, (f, v)))| {
            let grid = [(p % w) as f32, (p / w) as f32];
            for k in 0..2 {
                c[k] = match mode {
                    WarmStart::Off => grid[k] + v[k],
                    WarmStart::AddToInitial => (grid[k] + f[k]) + v[k],
                    WarmStart::ReplaceInitial => grid[k] + f[k],
                };
            }
        });
}

//! Forward-backward consistency: a flow vector is trusted where the backward flow, sampled where it
//! points, brings it back: `|f + b(x + f)|² < α(|f|² + |b(x + f)|²) + β` (Sundaram et al., 2010).

use rayon::prelude::*;

/// The test's constants; the defaults are the classic ones.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Consistency {
    pub alpha: f32,
    /// In squared pixels.
    pub beta: f32,
}

impl Default for Consistency {
    fn default() -> Self {
        Consistency {
            alpha: 0.01,
            beta: 0.5,
        }
    }
}

/// A `height × width` plane of `T`, rows `stride` elements apart.
pub struct PlaneMut<'a, T> {
    pub data: &'a mut [T],
    pub stride: usize,
}

/// Value of `validity` where the test passes; 0 where it fails or the vector leaves the frame.
pub const VALID: u8 = 255;

/// Writes `VALID` or 0 per pixel of a `height × width` frame from the interleaved forward and
/// backward flows (`stride` floats per row each).
#[allow(clippy::too_many_arguments)]
pub fn validity(
    forward: &[f32],
    forward_stride: usize,
    backward: &[f32],
    backward_stride: usize,
    (height, width): (usize, usize),
    c: Consistency,
    out: &mut [u8],
    out_stride: usize,
) {
    let out = &mut out[..(height - 1) * out_stride + width];
    out.par_chunks_mut(out_stride)
        .enumerate()
        .for_each(|(y, row)| {
            let f = &forward[y * forward_stride..][..2 * width];
            for (x, v) in row[..width].iter_mut().enumerate() {
                let (u, w) = (f[2 * x], f[2 * x + 1]);
                let consistent = sample(
                    backward,
                    backward_stride,
                    (height, width),
                    x as f32 + u,
                    y as f32 + w,
                )
                .is_some_and(|(bu, bv)| {
                    let (du, dv) = (u + bu, w + bv);
                    du * du + dv * dv < c.alpha * (u * u + w * w + bu * bu + bv * bv) + c.beta
                });
                *v = if consistent { VALID } else { 0 };
            }
        });
}

/// Bilinear sample of an interleaved flow at `(x, y)`; `None` outside the frame.
fn sample(
    flow: &[f32],
    stride: usize,
    (h, w): (usize, usize),
    x: f32,
    y: f32,
) -> Option<(f32, f32)> {
    if !(x >= 0.0 && y >= 0.0 && x <= (w - 1) as f32 && y <= (h - 1) as f32) {
        return None;
    }
    let (x0, y0) = (x.floor() as usize, y.floor() as usize);
    let (x1, y1) = ((x0 + 1).min(w - 1), (y0 + 1).min(h - 1));
    let (ax, ay) = (x - x0 as f32, y - y0 as f32);
    let at = |xx: usize, yy: usize, k: usize| flow[yy * stride + 2 * xx + k];
    let mix = |k| {
        (1.0 - ay) * ((1.0 - ax) * at(x0, y0, k) + ax * at(x1, y0, k))
            + ay * ((1.0 - ax) * at(x0, y1, k) + ax * at(x1, y1, k))
    };
    Some((mix(0), mix(1)))
}

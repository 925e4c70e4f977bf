//! Bilinear sampling with zero padding, with `grid_sample(align_corners=True)` semantics.

/// The four taps of a bilinear sample: integer corner and weights in the order north-west, north-east,
/// south-west, south-east.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Bilinear {
    pub x0: i32,
    pub y0: i32,
    pub weights: [f32; 4],
}

/// Reproduces the normalise/denormalise round trip of the reference sampler (`2x/(W−1) − 1`, then
/// `(x + 1)·((W−1)/2)`), so coordinates agree with it to the last bit in most cases.
#[inline]
pub fn align_corners_round_trip(x: f32, size: usize) -> f32 {
    let span = (size - 1) as f32;
    let normalised = 2.0 * x / span - 1.0;
    (normalised + 1.0) * (span / 2.0)
}

#[inline]
pub fn bilinear(x: f32, y: f32) -> Bilinear {
    let (fx, fy) = (x.floor(), y.floor());
    let (tx, ty) = (x - fx, y - fy);
    let (ex, sy) = (1.0 - tx, 1.0 - ty);
    Bilinear {
        x0: fx as i32,
        y0: fy as i32,
        weights: [sy * ex, sy * tx, ty * ex, ty * tx],
    }
}

impl Bilinear {
    /// `Σ weight · value(x, y)` over the four taps, `value` giving 0 outside the grid.
    #[inline]
    pub fn sample(&self, w: usize, h: usize, mut value: impl FnMut(usize, usize) -> f32) -> f32 {
        let corners = [(0, 0), (1, 0), (0, 1), (1, 1)];
        let mut acc = 0.0;
        for ((dx, dy), weight) in corners.into_iter().zip(self.weights) {
            let (x, y) = (self.x0 + dx, self.y0 + dy);
            let inside = x >= 0 && y >= 0 && (x as usize) < w && (y as usize) < h;
            let v = if inside {
                value(x as usize, y as usize)
            } else {
                0.0
            };
            acc += v * weight;
        }
        acc
    }
}

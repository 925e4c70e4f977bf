//! Flow as colour: the Middlebury colour wheel of Baker et al. (hue = direction, saturation = magnitude
//! relative to the largest in the image).

/// Segment lengths of the wheel: red–yellow, yellow–green, green–cyan, cyan–blue, blue–magenta,
/// magenta–red.
const SEGMENTS: [usize; 6] = [15, 6, 4, 11, 13, 6];

fn wheel() -> Vec<[f32; 3]> {
    let mut colours = Vec::with_capacity(SEGMENTS.iter().sum());
    // Each segment ramps one channel up or down while the other two are fixed.
    let ramps: [(usize, bool, [f32; 3]); 6] = [
        (1, true, [1.0, 0.0, 0.0]),
        (0, false, [1.0, 1.0, 0.0]),
        (2, true, [0.0, 1.0, 0.0]),
        (1, false, [0.0, 1.0, 1.0]),
        (0, true, [0.0, 0.0, 1.0]),
        (2, false, [1.0, 0.0, 1.0]),
    ];
    for (&n, &(channel, up, base)) in SEGMENTS.iter().zip(&ramps) {
        for i in 0..n {
            let mut c = base;
            let t = i as f32 / n as f32;
            c[channel] = if up { t } else { 1.0 - t };
            colours.push(c);
        }
    }
    colours
}

/// RGB8 image of the flow (`height` rows of `width` interleaved (u, v), `stride` floats apart). Pixels
/// with a non-finite flow are black.
pub fn flow_to_rgb(flow: &[f32], width: usize, height: usize, stride: usize) -> Vec<u8> {
    let pixels = || {
        flow.chunks(stride)
            .take(height)
            .flat_map(|row| row[..2 * width].chunks_exact(2))
    };
    let max_radius = pixels()
        .filter(|uv| uv[0].is_finite() && uv[1].is_finite())
        .map(|uv| uv[0].hypot(uv[1]))
        .fold(0f32, f32::max)
        .max(1e-6);
    let colours = wheel();
    let n = colours.len();
    let mut rgb = Vec::with_capacity(width * height * 3);
    for uv in pixels() {
        let (u, v) = (uv[0] / max_radius, uv[1] / max_radius);
        if !(u.is_finite() && v.is_finite()) {
            rgb.extend_from_slice(&[0, 0, 0]);
            continue;
        }
        let radius = u.hypot(v);
        let angle = (-v).atan2(-u) / std::f32::consts::PI;
        let position = (angle + 1.0) / 2.0 * (n - 1) as f32;
        let k0 = (position.floor() as usize).min(n - 1);
        let k1 = (k0 + 1) % n;
        let f = position - k0 as f32;
        // `ch` blends the same channel of two wheel colours.
        #[allow(clippy::needless_range_loop)]
        for ch in 0..3 {
            let c = (1.0 - f) * colours[k0][ch] + f * colours[k1][ch];
            let c = if radius <= 1.0 {
                1.0 - radius * (1.0 - c)
            } else {
                c * 0.75
            };
            rgb.push((255.0 * c).round().clamp(0.0, 255.0) as u8);
        }
    }
    rgb
}

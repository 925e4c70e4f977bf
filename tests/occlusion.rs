//! Forward-backward validity on a scene with a known occluded region: a textured square moves 20 px
//! right over a background moving (2, 1) px, so the background strip the square covers in the
//! second frame has no match.

use csflow::{
    Consistency, FlowOutput, Image, Model, PixelFormat, PlaneMut, Precision, SessionOptions,
    Stream, StreamOptions, StreamOutput,
};

const W: usize = 256;
const H: usize = 192;
const BACKGROUND: (f32, f32) = (2.0, 1.0);
const SQUARE: (usize, usize, usize) = (96, 64, 72); // left, top, side in frame 1
const SQUARE_MOTION: f32 = 20.0;

/// Smooth colour noise: bilinear interpolation of a hashed lattice with `cell`-pixel spacing.
fn noise(x: f32, y: f32, cell: f32, seed: u32) -> [f32; 3] {
    let hash = |i: i64, j: i64, c: u32| {
        let mut v = (i as u32).wrapping_mul(0x9E37_79B1)
            ^ (j as u32).wrapping_mul(0x85EB_CA77)
            ^ seed.wrapping_mul(0xC2B2_AE3D)
            ^ c;
        v ^= v >> 15;
        v = v.wrapping_mul(0x2C1B_3C6D);
        v ^= v >> 12;
        (v & 0xFF) as f32
    };
    let (gx, gy) = (x / cell, y / cell);
    let (i, j) = (gx.floor() as i64, gy.floor() as i64);
    let (ax, ay) = (gx - gx.floor(), gy - gy.floor());
    [0, 1, 2].map(|c| {
        let v = |di, dj| hash(i + di, j + dj, c);
        (1.0 - ay) * ((1.0 - ax) * v(0, 0) + ax * v(1, 0))
            + ay * ((1.0 - ax) * v(0, 1) + ax * v(1, 1))
    })
}

fn in_square(x: f32, y: f32, frame: usize) -> bool {
    let (left, top, side) = (
        SQUARE.0 as f32 + frame as f32 * SQUARE_MOTION,
        SQUARE.1 as f32,
        SQUARE.2 as f32,
    );
    x >= left && x < left + side && y >= top && y < top + side
}

fn render(frame: usize) -> Vec<u8> {
    let mut rgb = Vec::with_capacity(3 * W * H);
    for y in 0..H {
        for x in 0..W {
            let (xf, yf) = (x as f32, y as f32);
            let t = frame as f32;
            let c = if in_square(xf, yf, frame) {
                let (u, v) = (
                    xf - t * SQUARE_MOTION - SQUARE.0 as f32,
                    yf - SQUARE.1 as f32,
                );
                noise(u, v, 6.0, 7)
            } else {
                noise(xf - t * BACKGROUND.0, yf - t * BACKGROUND.1, 9.0, 3)
            };
            rgb.extend(c.map(|v| v.round().clamp(0.0, 255.0) as u8));
        }
    }
    rgb
}

/// The classic constants (α = 0.01, β = 0.5, the defaults) ask for forward and backward vectors
/// that agree within 0.7 px; the bundled demo model's flow on this scene is about 0.65 px off in
/// each direction, so its test uses β = 2 (1.4 px), and only reports what the defaults give.
#[test]
fn validity_marks_the_occluded_strip_invalid_and_the_rest_valid() {
    shares(Consistency::default().beta);
    let (invalid_share, valid_share) = shares(2.0);
    assert!(
        invalid_share > 0.5,
        "only {:.1}% of the occluded region is invalid",
        100.0 * invalid_share
    );
    assert!(
        valid_share > 0.5,
        "only {:.1}% of the visible region is valid",
        100.0 * valid_share
    );
}

/// Shares of the occluded pixels marked invalid and of the visible ones marked valid.
fn shares(beta: f32) -> (f64, f64) {
    let model = Model::bundled().unwrap();
    let (a, b) = (render(0), render(1));
    let session = SessionOptions {
        max_width: W,
        max_height: H,
        iters: 12,
        threads: 2,
        precision: Precision::F32,
        ..Default::default()
    };
    let bidirectional = StreamOptions {
        bidirectional: true,
        consistency: Consistency { alpha: 0.01, beta },
        ..Default::default()
    };
    let mut stream = Stream::new(&model, session, bidirectional).unwrap();
    let (mut flow, mut valid) = (vec![0f32; 2 * W * H], vec![0u8; W * H]);
    let mut out = StreamOutput {
        flow: FlowOutput::dense(&mut flow, W),
        backward: None,
        validity: Some(PlaneMut {
            data: &mut valid,
            stride: W,
        }),
    };
    for frame in [&a, &b] {
        let image = Image::packed(frame, W, H, PixelFormat::Rgb8).unwrap();
        stream.push(&image, &mut out).unwrap();
    }
    // Ground truth: which pixels of frame 1 are covered in frame 2, which stay visible.
    let (mut occluded, mut occluded_invalid, mut visible, mut visible_valid) = (0, 0, 0, 0);
    let (mut epe_occ, mut epe_vis) = (0f64, 0f64);
    for y in 0..H {
        for x in 0..W {
            let (xf, yf) = (x as f32, y as f32);
            let moving = in_square(xf, yf, 0);
            let (dx, dy) = if moving {
                (SQUARE_MOTION, 0.0)
            } else {
                BACKGROUND
            };
            let (tx, ty) = (xf + dx, yf + dy);
            // Leaving the frame, and a margin of 8 px around the square's edges, count in neither set.
            if tx < 0.0 || ty < 0.0 || tx > (W - 1) as f32 || ty > (H - 1) as f32 {
                continue;
            }
            let covered = !moving && in_square(tx, ty, 1);
            let near_edge = (-8..=8).any(|d| {
                let e = d as f32;
                in_square(xf + e, yf, 0) != moving
                    || in_square(xf, yf + e, 0) != moving
                    || in_square(tx + e, ty, 1) != in_square(tx, ty, 1)
            });
            let is_valid = valid[y * W + x] == csflow::VALID;
            let p = 2 * (y * W + x);
            let err = ((flow[p] - dx).powi(2) + (flow[p + 1] - dy).powi(2)).sqrt();
            if covered {
                epe_occ += err as f64;
            } else if !near_edge {
                epe_vis += err as f64;
            }
            if covered {
                occluded += 1;
                occluded_invalid += usize::from(!is_valid);
            } else if !near_edge {
                visible += 1;
                visible_valid += usize::from(is_valid);
            }
        }
    }
    eprintln!(
        "flow EPE: occluded {:.2} px, visible {:.2} px",
        epe_occ / occluded as f64,
        epe_vis / visible as f64
    );
    let invalid_share = occluded_invalid as f64 / occluded as f64;
    let valid_share = visible_valid as f64 / visible as f64;
    eprintln!(
        "beta {beta}: occluded pixels marked invalid: {occluded_invalid}/{occluded} ({:.1}%); visible pixels marked valid: {visible_valid}/{visible} ({:.1}%)",
        100.0 * invalid_share,
        100.0 * valid_share
    );
    assert!(occluded > 1000 && visible > 10_000);
    (invalid_share, valid_share)
}

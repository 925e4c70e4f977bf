//! YUV input: the fixed-point matrices, hand-derived pixels of every format (layout, chroma siting,
//! strides), size checks, and whole frames through a session against the same frame given as RGB.

use csflow::yuv::Coefficients;
use csflow::{
    Error, FlowOutput, Image, PixelFormat, Plane, Session, SessionOptions, YuvEncoding, YuvMatrix,
    YuvRange,
};

const ENCODINGS: [(YuvMatrix, YuvRange); 4] = [
    (YuvMatrix::Bt601, YuvRange::Limited),
    (YuvMatrix::Bt601, YuvRange::Full),
    (YuvMatrix::Bt709, YuvRange::Limited),
    (YuvMatrix::Bt709, YuvRange::Full),
];

fn encoding((matrix, range): (YuvMatrix, YuvRange)) -> YuvEncoding {
    YuvEncoding { matrix, range }
}

/// The integers of `Coefficients::of` are `round(2^16 · c)` of the matrix definition.
#[test]
fn coefficients_follow_from_the_matrix_definition() {
    for e in ENCODINGS {
        let (kr, kb) = match e.0 {
            YuvMatrix::Bt601 => (0.299f64, 0.114),
            YuvMatrix::Bt709 => (0.2126, 0.0722),
        };
        let kg = 1.0 - kr - kb;
        let (ys, cs, y0) = match e.1 {
            YuvRange::Limited => (255.0 / 219.0, 255.0 / 224.0, 16),
            YuvRange::Full => (1.0, 1.0, 0),
        };
        let fixed = |c: f64| (c * 65536.0).round() as i32;
        let expected = Coefficients {
            y0,
            cy: fixed(ys),
            rv: fixed(2.0 * (1.0 - kr) * cs),
            gu: fixed(-2.0 * kb * (1.0 - kb) / kg * cs),
            gv: fixed(-2.0 * kr * (1.0 - kr) / kg * cs),
            bu: fixed(2.0 * (1.0 - kb) * cs),
        };
        assert_eq!(Coefficients::of(encoding(e)), expected, "{e:?}");
    }
}

/// Pixels worked out by hand from the formula in `csflow::yuv`, e.g. BT.601 limited Y=81, U=90,
/// V=240: luma = 76309·65 + 2^15 = 4992853; R = (4992853 + 104597·112) >> 16 = 254;
/// G = (4992853 + 25675·38 − 53279·112) >> 16 = 0; B = (4992853 − 132201·38) >> 16 = −1 → 0.
#[test]
fn hand_derived_pixels_of_each_matrix() {
    type Case = ((YuvMatrix, YuvRange), [[u8; 3]; 3]);
    let cases: [Case; 4] = [
        (ENCODINGS[0], [[254, 0, 0], [255, 199, 77], [0, 0, 0]]),
        (ENCODINGS[1], [[238, 14, 14], [255, 186, 80], [10, 10, 10]]),
        (ENCODINGS[2], [[255, 24, 0], [255, 201, 71], [0, 0, 0]]),
        (ENCODINGS[3], [[255, 36, 10], [255, 188, 74], [10, 10, 10]]),
    ];
    for (e, expected) in cases {
        let k = Coefficients::of(encoding(e));
        let got = [k.rgb(81, 90, 240), k.rgb(200, 60, 180), k.rgb(10, 128, 128)];
        assert_eq!(got, expected, "{e:?}");
    }
    let k = Coefficients::of(YuvEncoding::default());
    assert_eq!(k.rgb(16, 128, 128), [0, 0, 0]);
    assert_eq!(k.rgb(235, 128, 128), [255, 255, 255]);
}

/// One 4×4 picture in every format. Luma rows `LUMA`; chroma (U, V) of the 2×2 blocks `CHROMA`
/// (4:2:2 formats repeat it on both rows of a block); rows padded to a stride of 7 or 10 bytes with
/// 0xEE, which must never be read.
const LUMA: [[u8; 4]; 4] = [
    [16, 235, 81, 145],
    [41, 210, 128, 128],
    [16, 235, 81, 145],
    [41, 210, 128, 128],
];
const CHROMA: [[(u8, u8); 2]; 2] = [[(128, 128), (90, 240)], [(90, 240), (128, 128)]];
/// BT.601 limited range, by hand as above: e.g. (1, 2) is Y=235 with U=90, V=240:
/// R = (76309·219 + 2^15 + 104597·112) >> 16 = 434 → 255, G = 179, B = 178.
const EXPECTED: [[[u8; 3]; 4]; 4] = [
    [[0, 0, 0], [255, 255, 255], [254, 0, 0], [255, 74, 74]],
    [[29, 29, 29], [226, 226, 226], [255, 54, 54], [255, 54, 54]],
    [[179, 0, 0], [255, 179, 178], [76, 76, 76], [150, 150, 150]],
    [
        [208, 0, 0],
        [255, 150, 149],
        [130, 130, 130],
        [130, 130, 130],
    ],
];
const PAD: u8 = 0xEE;

fn padded(rows: &[Vec<u8>], stride: usize) -> Vec<u8> {
    rows.iter()
        .flat_map(|r| {
            let mut r = r.clone();
            r.resize(stride, PAD);
            r
        })
        .collect()
}

struct Planes {
    format: PixelFormat,
    planes: Vec<(Vec<u8>, usize)>,
}

fn test_picture(format: PixelFormat) -> Planes {
    let luma: Vec<Vec<u8>> = LUMA.iter().map(|r| r.to_vec()).collect();
    let chroma_row = |by: usize, order: fn((u8, u8)) -> [u8; 2]| -> Vec<u8> {
        CHROMA[by].iter().flat_map(|&c| order(c)).collect()
    };
    let uv = |(u, v): (u8, u8)| [u, v];
    let vu = |(u, v): (u8, u8)| [v, u];
    let planes = match format {
        PixelFormat::Nv12 | PixelFormat::Nv21 => {
            let order = if format == PixelFormat::Nv12 { uv } else { vu };
            let c: Vec<Vec<u8>> = (0..2).map(|by| chroma_row(by, order)).collect();
            vec![(padded(&luma, 7), 7), (padded(&c, 10), 10)]
        }
        PixelFormat::I420 => {
            let u: Vec<Vec<u8>> = (0..2).map(|by| CHROMA[by].map(|c| c.0).to_vec()).collect();
            let v: Vec<Vec<u8>> = (0..2).map(|by| CHROMA[by].map(|c| c.1).to_vec()).collect();
            vec![
                (padded(&luma, 7), 7),
                (padded(&u, 3), 3),
                (padded(&v, 5), 5),
            ]
        }
        PixelFormat::Yuyv | PixelFormat::Uyvy => {
            let rows: Vec<Vec<u8>> = (0..4)
                .map(|y| {
                    (0..2)
                        .flat_map(|bx| {
                            let (y0, y1) = (LUMA[y][2 * bx], LUMA[y][2 * bx + 1]);
                            let (u, v) = CHROMA[y / 2][bx];
                            if format == PixelFormat::Yuyv {
                                [y0, u, y1, v]
                            } else {
                                [u, y0, v, y1]
                            }
                        })
                        .collect()
                })
                .collect();
            vec![(padded(&rows, 10), 10)]
        }
        _ => unreachable!(),
    };
    Planes { format, planes }
}

const YUV_FORMATS: [PixelFormat; 5] = [
    PixelFormat::Nv12,
    PixelFormat::Nv21,
    PixelFormat::I420,
    PixelFormat::Yuyv,
    PixelFormat::Uyvy,
];

fn pixels(image: &Image) -> [[[u8; 3]; 4]; 4] {
    let mut out = [[[0; 3]; 4]; 4];
    for (y, row) in out.iter_mut().enumerate() {
        for (x, px) in row.iter_mut().enumerate() {
            *px = image.rgb(x, y, YuvEncoding::default());
        }
    }
    out
}

#[test]
fn every_format_gives_the_hand_derived_pixels_from_separate_planes() {
    for format in YUV_FORMATS {
        let p = test_picture(format);
        let planes: Vec<Plane> = p
            .planes
            .iter()
            .map(|(data, stride)| Plane {
                data,
                stride: *stride,
            })
            .collect();
        let image = Image::from_planes(&planes, 4, 4, p.format).unwrap();
        assert_eq!(pixels(&image), EXPECTED, "{format:?}");
    }
}

/// The one-buffer layout: chroma rows after the luma rows (I420: `stride / 2` apart).
#[test]
fn every_format_gives_the_hand_derived_pixels_from_one_buffer() {
    for format in YUV_FORMATS {
        let stride = if format.planes() == 1 { 10 } else { 8 };
        let p = test_picture(format);
        let mut buffer = Vec::new();
        for (i, (data, s)) in p.planes.iter().enumerate() {
            let chroma_stride = match (format, i) {
                (_, 0) | (PixelFormat::Nv12 | PixelFormat::Nv21, _) => stride,
                _ => stride / 2,
            };
            for row in data.chunks(*s) {
                let mut row = row.to_vec();
                row.resize(chroma_stride, PAD);
                buffer.extend(row);
            }
        }
        // The last row needs no padding after it; one byte less is too short.
        let end = buffer.iter().rposition(|&b| b != PAD).unwrap() + 1;
        let image = Image::new(&buffer[..end], 4, 4, stride, format).unwrap();
        assert_eq!(pixels(&image), EXPECTED, "{format:?}");
        assert!(Image::new(&buffer[..end - 1], 4, 4, stride, format).is_err());
    }
}

#[test]
fn odd_sizes_short_planes_and_wrong_plane_counts_are_errors() {
    let buf = vec![128u8; 1000];
    for (format, w, h, what) in [
        (PixelFormat::Nv12, 5, 4, "even width and height"),
        (PixelFormat::I420, 4, 3, "even width and height"),
        (PixelFormat::Yuyv, 3, 4, "even width"),
        (PixelFormat::Uyvy, 7, 3, "even width"),
    ] {
        let err = Image::new(&buf, w, h, 2 * w, format).unwrap_err();
        assert!(
            matches!(&err, Error::InvalidArgument(m) if m.contains(what) && m.contains(&format!("{w}x{h}"))),
            "{format:?}: {err}"
        );
    }
    assert!(Image::new(&buf, 7, 4, 14, PixelFormat::Yuyv).is_err());
    assert!(Image::new(&buf, 3, 3, 9, PixelFormat::Rgb8).is_ok());
    let y = Plane {
        data: &buf[..16],
        stride: 4,
    };
    let short = Plane {
        data: &buf[..7],
        stride: 4,
    };
    let err = Image::from_planes(&[y, short], 4, 4, PixelFormat::Nv12).unwrap_err();
    assert!(err.to_string().contains("UV plane holds 7 bytes"), "{err}");
    let err = Image::from_planes(&[y], 4, 4, PixelFormat::I420).unwrap_err();
    assert!(err.to_string().contains("has 3 planes, 1 given"), "{err}");
    let narrow = Plane {
        data: &buf,
        stride: 1,
    };
    let err = Image::from_planes(&[y, narrow, narrow], 4, 4, PixelFormat::I420).unwrap_err();
    assert!(err.to_string().contains("U plane stride 1"), "{err}");
    let err = Image::new(&buf, 4, 4, 5, PixelFormat::I420).unwrap_err();
    assert!(err.to_string().contains("even stride"), "{err}");
}

/// A deterministic camera-like frame: smooth colour gradients and a sharp square.
fn yuv444(w: usize, h: usize, shift: usize) -> Vec<[u8; 3]> {
    (0..w * h)
        .map(|i| {
            let (x, y) = ((i % w + shift) as f32, (i / w) as f32);
            let square = (40.0..80.0).contains(&x) && (30.0..70.0).contains(&y);
            let luma =
                60.0 + 50.0 * (x * 0.11).sin() * (y * 0.07).cos() + if square { 90.0 } else { 0.0 };
            let u = 128.0 + 60.0 * (x * 0.05 + y * 0.03).sin();
            let v = 128.0 + 60.0 * (y * 0.06 - x * 0.02).cos();
            [luma as u8, u as u8, v as u8]
        })
        .collect()
}

/// Subsamples a 4:4:4 frame into `format` (chroma of each block's top-left pixel), one buffer.
fn encode(src: &[[u8; 3]], w: usize, h: usize, format: PixelFormat) -> Vec<u8> {
    let at = |x: usize, y: usize| src[y * w + x];
    let mut out: Vec<u8> = Vec::new();
    match format {
        PixelFormat::Yuyv | PixelFormat::Uyvy => {
            for y in 0..h {
                for x in (0..w).step_by(2) {
                    let (a, b) = (at(x, y), at(x + 1, y));
                    out.extend(if format == PixelFormat::Yuyv {
                        [a[0], a[1], b[0], a[2]]
                    } else {
                        [a[1], a[0], a[2], b[0]]
                    });
                }
            }
        }
        _ => {
            out.extend(src.iter().map(|p| p[0]));
            let blocks = || {
                (0..h)
                    .step_by(2)
                    .flat_map(move |y| (0..w).step_by(2).map(move |x| (x, y)))
            };
            match format {
                PixelFormat::Nv12 => {
                    out.extend(blocks().flat_map(|(x, y)| [at(x, y)[1], at(x, y)[2]]))
                }
                PixelFormat::Nv21 => {
                    out.extend(blocks().flat_map(|(x, y)| [at(x, y)[2], at(x, y)[1]]))
                }
                _ => {
                    out.extend(blocks().map(|(x, y)| at(x, y)[1]));
                    out.extend(blocks().map(|(x, y)| at(x, y)[2]));
                }
            }
        }
    }
    out
}

/// Every format, every encoding, through a session: the flow equals the flow of the RGB frames made
/// by applying the documented formula (a plain loop here) to the 4:4:4 source with the same chroma.
#[test]
fn sessions_convert_yuv_frames_exactly_as_the_formula() {
    let (w, h) = (160, 128);
    let model = csflow::Model::bundled().unwrap();
    let sources = [yuv444(w, h, 0), yuv444(w, h, 3)];
    for (i, format) in YUV_FORMATS.into_iter().enumerate() {
        let e = encoding(ENCODINGS[i % 4]);
        let k = Coefficients::of(e);
        let options = SessionOptions {
            max_width: w,
            max_height: h,
            iters: 1,
            threads: 2,
            yuv: e,
            ..Default::default()
        };
        let mut session = Session::new(&model, options).unwrap();
        let yuv: Vec<Vec<u8>> = sources.iter().map(|s| encode(s, w, h, format)).collect();
        let rgb: Vec<Vec<u8>> = sources
            .iter()
            .map(|s| {
                (0..w * h)
                    .flat_map(|i| {
                        let (x, y) = (i % w, i / w);
                        let chroma = if format.planes() == 1 {
                            (x & !1, y)
                        } else {
                            (x & !1, y & !1)
                        };
                        let c = s[chroma.1 * w + chroma.0];
                        k.rgb(s[i][0], c[1], c[2])
                    })
                    .collect()
            })
            .collect();
        let stride = w * format.bytes_per_pixel();
        let flow_of = |session: &mut Session, frames: [Image; 2]| {
            let mut flow = vec![0f32; 2 * w * h];
            session
                .run(&frames[0], &frames[1], &mut FlowOutput::dense(&mut flow, w))
                .unwrap();
            flow
        };
        let from_yuv = flow_of(
            &mut session,
            [0, 1].map(|f| Image::new(&yuv[f], w, h, stride, format).unwrap()),
        );
        let from_rgb = flow_of(
            &mut session,
            [0, 1].map(|f| Image::packed(&rgb[f], w, h, PixelFormat::Rgb8).unwrap()),
        );
        assert!(from_yuv.iter().any(|&v| v != 0.0));
        assert_eq!(from_yuv, from_rgb, "{format:?} {e:?}");
    }
}

/// Against OpenCV's `cvtColor` (BT.601 limited range), on the seeded random 64×32 frame of
/// `tools/yuv_opencv.py` (every code value, footroom included; the fixture holds its inputs and
/// OpenCV's RGB): at most 1 apart where Y ≥ 16; below, cvtColor first raises Y to 16, and with that
/// done to the input the engine is again within 1 everywhere.
#[test]
fn every_format_is_within_one_of_opencv() {
    let (w, h) = (64usize, 32usize);
    let bytes = std::fs::read(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/fixtures/yuv/opencv-bt601-limited.bin"
    ))
    .unwrap();
    let mut parts = Vec::new();
    let mut rest = &bytes[..];
    for len in [w * h, w * h / 4, w * h / 4, w * h / 2, w * h / 2] {
        let (a, b) = rest.split_at(len);
        parts.push(a.to_vec());
        rest = b;
    }
    let opencv: Vec<&[u8]> = rest.chunks(w * h * 3).collect();
    assert_eq!(opencv.len(), 5);
    let (u420, v420, u422, v422) = (&parts[1], &parts[2], &parts[3], &parts[4]);
    let footroom_raised: Vec<u8> = parts[0].iter().map(|&y| y.max(16)).collect();
    for luma in [&parts[0], &footroom_raised] {
        let frames: [(PixelFormat, Vec<u8>); 5] = [
            (
                PixelFormat::Nv12,
                [&luma[..], &interleave(u420, v420)].concat(),
            ),
            (
                PixelFormat::Nv21,
                [&luma[..], &interleave(v420, u420)].concat(),
            ),
            (PixelFormat::I420, [&luma[..], u420, v420].concat()),
            (PixelFormat::Yuyv, pairs(luma, u422, v422, [0, 1, 2, 3])),
            (PixelFormat::Uyvy, pairs(luma, u422, v422, [1, 0, 3, 2])),
        ];
        for ((format, data), theirs) in frames.iter().zip(&opencv) {
            let stride = w * format.bytes_per_pixel();
            let image = Image::new(data, w, h, stride, *format).unwrap();
            let (mut worst, mut off_by_one) = (0, 0);
            for y in 0..h {
                for x in 0..w {
                    if luma[y * w + x] < 16 {
                        continue;
                    }
                    let ours = image.rgb(x, y, YuvEncoding::default());
                    for c in 0..3 {
                        let d = (ours[c] as i32 - theirs[3 * (y * w + x) + c] as i32).abs();
                        worst = worst.max(d);
                        off_by_one += (d == 1) as usize;
                    }
                }
            }
            assert!(worst <= 1, "{format:?}: {worst}");
            assert!(
                off_by_one < w * h * 3 / 10,
                "{format:?}: {off_by_one} values off by one"
            );
        }
    }
}

fn interleave(a: &[u8], b: &[u8]) -> Vec<u8> {
    a.iter().zip(b).flat_map(|(&a, &b)| [a, b]).collect()
}

/// 4:2:2 packed rows from a luma plane and half-width chroma planes; `order` places Y0, U, Y1, V.
fn pairs(luma: &[u8], u: &[u8], v: &[u8], order: [usize; 4]) -> Vec<u8> {
    (0..u.len())
        .flat_map(|i| {
            let samples = [luma[2 * i], u[i], luma[2 * i + 1], v[i]];
            let mut out = [0; 4];
            for (s, &o) in samples.iter().zip(&order) {
                out[o] = *s;
            }
            out
        })
        .collect()
}

//! Flow file formats: round trips bit-exact where the format allows, the stored layout checked word by
//! word, bad files rejected with the file's name.

use csflow::formats::{self, kitti, pfm, pfm::Pfm, FlowMap};
use std::path::PathBuf;

fn temp(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("csflow-formats-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir.join(name)
}

fn bits(values: &[f32]) -> Vec<u32> {
    values.iter().map(|v| v.to_bits()).collect()
}

#[test]
fn flo_round_trip_keeps_every_bit_and_marks_unknown_flow_invalid() {
    let uv = vec![
        0.0,
        -0.0,
        1.5e-40,
        -123.456,
        1e10,
        3.0,
        f32::MAX,
        f32::INFINITY,
        7.25,
        -1e9,
        0.1,
        0.2,
    ];
    let path = temp("round.flo");
    csflow::flo::write(&path, &uv, 3, 2, 6).unwrap();
    let (w, h, back) = csflow::flo::read(&path).unwrap();
    assert_eq!((w, h), (3, 2));
    assert_eq!(bits(&back), bits(&uv));
    let map = formats::read_flow(&path).unwrap();
    // 1e10 and above-threshold or infinite components are Middlebury's "unknown"; -1e9 is still known.
    assert_eq!(map.valid, vec![true, true, false, false, true, true]);
}

/// A flow on KITTI's 1/64 px grid, over the whole representable range, with invalid pixels.
fn kitti_flow() -> FlowMap {
    let (width, height) = (7, 5);
    let mut uv = Vec::new();
    let mut valid = Vec::new();
    for i in 0..width * height {
        let is_valid = i % 4 != 1;
        let u = -512.0 + (i as f32 * 1499.0) % 65536.0 / 64.0;
        let v = 32767.0 / 64.0 - (i as f32 * 977.0) % 65536.0 / 64.0;
        uv.extend_from_slice(&if is_valid { [u, v] } else { [0.0, 0.0] });
        valid.push(is_valid);
    }
    FlowMap {
        width,
        height,
        uv,
        valid,
    }
}

#[test]
fn kitti_png_round_trip_is_exact_on_the_grid_and_stores_the_documented_words() {
    let flow = kitti_flow();
    let path = temp("round_10.png");
    kitti::write(&path, &flow).unwrap();
    let back = kitti::read(&path).unwrap();
    assert_eq!(back, flow);
    assert_eq!(formats::read_flow(&path).unwrap(), flow);
    let bytes = std::fs::read(&path).unwrap();
    assert_eq!(
        kitti::encode(&kitti::decode(&bytes).unwrap()).unwrap(),
        bytes
    );

    // The words themselves, read with a plain PNG decoder: R = u·64 + 2^15, G = v·64 + 2^15, B = valid.
    let raw = image::open(&path).unwrap().into_rgb16();
    for (i, pixel) in raw.pixels().enumerate() {
        let expected = if flow.valid[i] {
            let word = |c: f32| (c * 64.0 + 32768.0) as u16;
            [word(flow.uv[2 * i]), word(flow.uv[2 * i + 1]), 1]
        } else {
            [0, 0, 0]
        };
        assert_eq!(pixel.0, expected, "pixel {i}");
    }
}

#[test]
fn kitti_png_rounds_to_the_nearest_step_clamps_and_drops_non_finite_flow() {
    let uv = vec![0.3, -0.3, 1000.0, -1000.0, f32::NAN, 1.0, 0.0078, 0.0079];
    let flow = FlowMap::dense(4, 1, uv);
    let back = kitti::decode(&kitti::encode(&flow).unwrap()).unwrap();
    assert_eq!(back.valid, vec![true, true, false, true]);
    assert_eq!(
        back.uv,
        vec![
            19.0 / 64.0,
            -19.0 / 64.0,
            32767.0 / 64.0,
            -512.0,
            0.0,
            0.0,
            0.0,
            1.0 / 64.0
        ]
    );
}

#[test]
fn kitti_png_rejects_other_pngs_by_name() {
    let path = temp("eight_bit.png");
    image::save_buffer(&path, &[0u8; 12], 2, 2, image::ColorType::Rgb8).unwrap();
    let message = kitti::read(&path).unwrap_err().to_string();
    assert!(
        message.contains("eight_bit.png") && message.contains("16-bit RGB"),
        "{message}"
    );
    let garbage = temp("garbage.png");
    std::fs::write(&garbage, b"not a png at all").unwrap();
    let message = formats::read_flow(&garbage).unwrap_err().to_string();
    assert!(
        message.contains("garbage.png") && message.contains("not a readable PNG"),
        "{message}"
    );
    let message = kitti::read(&temp("absent.png")).unwrap_err().to_string();
    assert!(
        message.contains("cannot read") && message.contains("absent.png"),
        "{message}"
    );
}

#[test]
fn pfm_round_trips_one_and_three_channels_bit_exact() {
    for channels in [1, 3] {
        let (width, height) = (5, 3);
        let data: Vec<f32> = (0..width * height * channels)
            .map(|i| (i as f32 - 7.0) * 1.37e-3 * if i % 5 == 0 { 1e30 } else { 1.0 })
            .collect();
        let map = Pfm {
            width,
            height,
            channels,
            data,
        };
        let path = temp(&format!("round{channels}.pfm"));
        pfm::write(&path, &map).unwrap();
        let back = pfm::read(&path).unwrap();
        assert_eq!((back.width, back.height, back.channels), (5, 3, channels));
        assert_eq!(bits(&back.data), bits(&map.data));
    }
}

/// A PFM written by hand: header, then rows bottom to top in the byte order the scale's sign gives.
fn hand_made(magic: &str, scale: &str, rows_top_first: &[Vec<f32>], big_endian: bool) -> Vec<u8> {
    let width = rows_top_first[0].len() / if magic == "PF" { 3 } else { 1 };
    let mut bytes = format!("{magic}\n{width} {}\n{scale}\n", rows_top_first.len()).into_bytes();
    for row in rows_top_first.iter().rev() {
        for v in row {
            bytes.extend_from_slice(&if big_endian {
                v.to_be_bytes()
            } else {
                v.to_le_bytes()
            });
        }
    }
    bytes
}

#[test]
fn pfm_reads_either_byte_order_bottom_row_last_and_disparity_as_flow() {
    let rows = vec![
        vec![1.0, 2.0, 0.0, 3.0, 4.0, 0.0],
        vec![5.0, 6.0, 0.0, 7.0, -8.5, 0.0],
    ];
    for (scale, big) in [("1.0", true), ("-1.0", false), ("-0.5", false), ("2", true)] {
        let map = pfm::decode(&hand_made("PF", scale, &rows, big)).unwrap();
        assert_eq!(map.data, rows.concat(), "scale {scale}");
        let flow = map.to_flow().unwrap();
        assert_eq!(flow.uv, vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, -8.5]);
        assert!(flow.valid.iter().all(|&v| v));
    }
    let disparity = vec![vec![10.0, f32::INFINITY], vec![0.5, 59.75]];
    let path = temp("disp.pfm");
    std::fs::write(&path, hand_made("Pf", "-1", &disparity, false)).unwrap();
    let flow = formats::read_flow(&path).unwrap();
    assert_eq!((flow.width, flow.height), (2, 2));
    assert_eq!(flow.valid, vec![true, false, true, true]);
    let known: Vec<f32> = flow
        .uv
        .chunks(2)
        .zip(&flow.valid)
        .filter(|(_, &v)| v)
        .flat_map(|(p, _)| p.to_vec())
        .collect();
    assert_eq!(known, vec![-10.0, 0.0, -0.5, 0.0, -59.75, 0.0]);
}

#[test]
fn bad_pfm_files_are_named_and_explained() {
    let rows = vec![vec![1.0, 2.0, 3.0]];
    let good = hand_made("PF", "-1", &rows, false);
    let cases: Vec<(Vec<u8>, &str)> = vec![
        (b"P6\n1 1\n255\n...".to_vec(), "neither PF nor Pf"),
        (b"PF\n2".to_vec(), "truncated header"),
        (b"PF\n0 1\n-1\n".to_vec(), "bad size"),
        (hand_made("PF", "0", &rows, false), "bad scale"),
        (hand_made("PF", "nan", &rows, false), "bad scale"),
        (
            good[..good.len() - 1].to_vec(),
            "11 data bytes for a 1x1x3 map, expected 12",
        ),
        ([good.as_slice(), &[0]].concat(), "13 data bytes"),
    ];
    for (i, (bytes, expected)) in cases.into_iter().enumerate() {
        let path = temp(&format!("bad{i}.pfm"));
        std::fs::write(&path, bytes).unwrap();
        let message = formats::read_flow(&path).unwrap_err().to_string();
        assert!(
            message.contains(&format!("bad{i}.pfm")) && message.contains(expected),
            "case {i}: {message}"
        );
    }
    let message = formats::read_flow(&temp("flow.txt"))
        .unwrap_err()
        .to_string();
    assert!(message.contains("unknown flow format"), "{message}");
}

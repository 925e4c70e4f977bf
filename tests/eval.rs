//! `csflow eval` on small datasets made here in each benchmark's layout: the metrics it reports are
//! recomputed from the flow `csflow flow` gives for the same pairs and the ground truth written here;
//! the metric functions on hand-made values; wrong roots and missing or mismatched files named.
//!
//! `cargo test --release --test eval -- --nocapture` also prints each summary table.

use csflow::formats::{self, FlowMap};
use csflow::metrics::{angular_error_deg, endpoint_error, is_kitti_outlier, FlowErrors};
use serde_json::Value;
use std::path::{Path, PathBuf};
use std::process::Command;

fn csflow(args: &[&str]) -> (bool, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_csflow"))
        .args(args)
        .output()
        .unwrap();
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

/// A fresh directory for one test.
fn temp_dir(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("csflow-eval-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

fn create(path: &Path) -> &Path {
    std::fs::create_dir_all(path.parent().unwrap()).unwrap();
    path
}

/// A smooth texture with some detail, sampled at (x − dx, y − dy): the second frame of a pair moving by
/// (dx, dy).
fn texture(width: u32, height: u32, dx: f32, dy: f32, seed: u32) -> Vec<u8> {
    let mut rgb = Vec::with_capacity((width * height * 3) as usize);
    for y in 0..height {
        for x in 0..width {
            let (x, y) = (x as f32 - dx, y as f32 - dy);
            for c in 0..3 {
                let phase = (seed * 3 + c) as f32;
                let v = 0.5
                    + 0.25 * (0.21 * x + phase).sin() * (0.17 * y - phase).cos()
                    + 0.2 * (0.05 * (x + 2.0 * y) + phase * 0.7).sin();
                rgb.push((v.clamp(0.0, 1.0) * 255.0) as u8);
            }
        }
    }
    rgb
}

fn save_frame(path: &Path, width: u32, height: u32, dx: f32, dy: f32, seed: u32) {
    let rgb = texture(width, height, dx, dy, seed);
    image::save_buffer(create(path), &rgb, width, height, image::ColorType::Rgb8).unwrap();
}

/// Ground truth: the translation (dx, dy) plus a ramp, so that errors vary over the image.
fn gt_flow(width: usize, height: usize, dx: f32, dy: f32) -> Vec<f32> {
    (0..width * height)
        .flat_map(|i| {
            let (x, y) = ((i % width) as f32, (i / width) as f32);
            [dx + 0.02 * x, dy - 0.01 * y]
        })
        .collect()
}

/// The flow `csflow flow` computes for a pair.
fn flow_of(frame1: &Path, frame2: &Path, extra: &[&str]) -> Vec<f32> {
    let out = frame1.with_extension(format!("{}.flo", extra.join("_").replace("-", "")));
    let mut args = vec![
        "flow",
        frame1.to_str().unwrap(),
        frame2.to_str().unwrap(),
        "-o",
        out.to_str().unwrap(),
    ];
    args.extend_from_slice(extra);
    let (ok, _, stderr) = csflow(&args);
    assert!(ok, "{stderr}");
    csflow::flo::read(&out).unwrap().2
}

/// Runs `csflow eval` with a JSON output and returns (stdout, JSON).
fn eval(dir: &Path, args: &[&str]) -> (String, Value) {
    let json = dir.join("eval.json");
    let mut all = vec!["eval"];
    all.extend_from_slice(args);
    all.extend_from_slice(&["--json", json.to_str().unwrap(), "--quiet"]);
    let (ok, stdout, stderr) = csflow(&all);
    assert!(ok, "{args:?}: {stderr}");
    println!("$ csflow {}\n{stdout}", all.join(" "));
    let value: Value = serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    (stdout, value)
}

/// Independent of `csflow::metrics`: (EPE sum, outliers, AE sum in degrees, pixels) over valid pixels.
fn sums(flow: &[f32], gt: &FlowMap) -> (f64, u64, f64, u64) {
    let mut s = (0.0, 0, 0.0, 0);
    for i in (0..gt.valid.len()).filter(|&i| gt.valid[i]) {
        let (u, v) = (flow[2 * i] as f64, flow[2 * i + 1] as f64);
        let (gu, gv) = (gt.uv[2 * i] as f64, gt.uv[2 * i + 1] as f64);
        let epe = ((u - gu).powi(2) + (v - gv).powi(2)).sqrt();
        let magnitude = (gu * gu + gv * gv).sqrt();
        let cos =
            (1.0 + u * gu + v * gv) / ((1.0 + u * u + v * v) * (1.0 + gu * gu + gv * gv)).sqrt();
        s.0 += epe;
        s.1 += u64::from(epe > 3.0 && epe / magnitude > 0.05);
        s.2 += cos.min(1.0).acos().to_degrees();
        s.3 += 1;
    }
    s
}

fn close(actual: &Value, expected: f64, what: &str) {
    let actual = actual
        .as_f64()
        .unwrap_or_else(|| panic!("{what}: {actual}"));
    assert!(
        (actual - expected).abs() <= 1e-9 * expected.abs().max(1.0),
        "{what}: {actual} against {expected}"
    );
}

fn summary<'a>(json: &'a Value, set: &str, precision: &str) -> &'a Value {
    json["summary"]
        .as_array()
        .unwrap()
        .iter()
        .find(|s| s["set"] == set && s["precision"] == precision)
        .unwrap_or_else(|| panic!("no summary for {set} {precision}"))
}

fn pair<'a>(json: &'a Value, set: &str, name: &str) -> &'a Value {
    json["pairs"]
        .as_array()
        .unwrap()
        .iter()
        .find(|p| p["set"] == set && p["name"] == name)
        .unwrap_or_else(|| panic!("no pair {set} {name}"))
}

#[test]
fn metric_functions_on_hand_made_values() {
    assert_eq!(endpoint_error([4.0, 1.0], [1.0, 5.0]), 5.0);
    assert!((angular_error_deg([1.0, 0.0], [0.0, 0.0]) - 45.0).abs() < 1e-12);
    assert_eq!(angular_error_deg([2.5, -1.0], [2.5, -1.0]), 0.0);
    // (1, 1, 1) and (-1, -1, 1): cos = -1/3.
    let expected = (-1.0f64 / 3.0).acos().to_degrees();
    assert!((angular_error_deg([1.0, 1.0], [-1.0, -1.0]) - expected).abs() < 1e-12);
    assert!(!is_kitti_outlier(2.9, [0.0, 0.0]));
    assert!(is_kitti_outlier(3.5, [0.0, 0.0]));
    assert!(is_kitti_outlier(3.5, [60.0, 0.0]));
    assert!(!is_kitti_outlier(3.5, [60.0, 80.0])); // 3.5 < 5% of 100

    // 2x2: errors 5, 0, (invalid), 4; outliers: 5 px on |gt| = 0 yes, 4 px on |gt| = 100 no.
    let gt = FlowMap {
        width: 2,
        height: 2,
        uv: vec![0.0, 0.0, 1.0, 1.0, 9.0, 9.0, 60.0, 80.0],
        valid: vec![true, true, false, true],
    };
    let flow = [3.0, 4.0, 1.0, 1.0, 0.0, 0.0, 60.0, 84.0];
    let e = FlowErrors::measure(&flow, &gt).unwrap();
    assert_eq!(e.pixels, 3);
    assert_eq!(e.epe(), 3.0);
    assert_eq!(e.kitti_outliers, 1);
    assert!((e.fl_all_percent() - 100.0 / 3.0).abs() < 1e-12);
    assert_eq!(e.under, [1, 1, 2]);
    let ae = [
        angular_error_deg([3.0, 4.0], [0.0, 0.0]),
        0.0,
        angular_error_deg([60.0, 84.0], [60.0, 80.0]),
    ];
    assert!((e.angular_error_deg() - ae.iter().sum::<f64>() / 3.0).abs() < 1e-12);
    let mut pooled = e;
    pooled.add(&e);
    assert_eq!((pooled.pixels, pooled.epe()), (6, 3.0));
    assert!(FlowErrors::default().epe().is_nan());
    let message = FlowErrors::measure(&flow[..6], &gt)
        .unwrap_err()
        .to_string();
    assert!(
        message.contains("a 2x2 ground truth") && message.contains("6 values"),
        "{message}"
    );
}

/// Sintel: two scenes' worth of frames in both passes; one invalid mask.
#[test]
fn sintel_layout_all_pixel_epe_per_pass() {
    let dir = temp_dir("sintel");
    let (w, h) = (132u32, 124u32);
    let training = dir.join("training");
    let shifts = [(3.0, 1.0), (-2.0, 4.0)];
    for (p, pass) in ["clean", "final"].into_iter().enumerate() {
        for f in 0..3 {
            let (dx, dy) = if f == 0 { (0.0, 0.0) } else { shifts[f - 1] };
            let path = training.join(format!("{pass}/alley_1/frame_{:04}.png", f + 1));
            save_frame(&path, w, h, dx * f as f32, dy * f as f32, p as u32);
        }
    }
    for (f, &(dx, dy)) in shifts.iter().enumerate() {
        let gt = gt_flow(w as usize, h as usize, dx, dy);
        let path = training.join(format!("flow/alley_1/frame_{:04}.flo", f + 1));
        csflow::flo::write(create(&path), &gt, w as usize, h as usize, 2 * w as usize).unwrap();
    }
    // Left third of frame 1 invalid.
    let mask: Vec<u8> = (0..w * h)
        .map(|i| if i % w < w / 3 { 255 } else { 0 })
        .collect();
    let mask_path = training.join("invalid/alley_1/frame_0001.png");
    image::save_buffer(create(&mask_path), &mask, w, h, image::ColorType::L8).unwrap();

    let (stdout, json) = eval(
        &dir,
        &["--dataset", "sintel", dir.to_str().unwrap(), "--iters", "1"],
    );
    assert!(stdout.contains("EPE valid"), "{stdout}");
    assert_eq!(json["iters"], 1);
    assert_eq!(json["pad"], "sintel");
    for pass in ["clean", "final"] {
        let mut pooled = (0.0, 0);
        let mut masked = (0.0, 0);
        for f in 0..2 {
            let name = format!("alley_1/frame_{:04}", f + 1);
            let p = pair(&json, pass, &name);
            let frame = |k: usize| training.join(format!("{pass}/alley_1/frame_{k:04}.png"));
            let flow = flow_of(
                &frame(f + 1),
                &frame(f + 2),
                &["--iters", "1", "--pad", "sintel"],
            );
            let mut gt = formats::read_flow(p["gt"].as_str().unwrap().as_ref()).unwrap();
            let (epe, _, _, n) = sums(&flow, &gt);
            close(&p["profiles"]["f32"]["gt"]["epe"], epe / n as f64, &name);
            pooled = (pooled.0 + epe, pooled.1 + n);
            if f == 0 {
                for (i, valid) in gt.valid.iter_mut().enumerate() {
                    *valid = (i as u32 % w) >= w / 3;
                }
                let (epe, _, _, n) = sums(&flow, &gt);
                close(&p["profiles"]["f32"]["epe_valid"], epe / n as f64, "masked");
                masked = (masked.0 + epe, masked.1 + n);
            } else {
                assert!(p["profiles"]["f32"]["epe_valid"].is_null());
                assert!(p["profiles"]["f32"]["gt"]["under_1px_percent"].is_number());
            }
        }
        let s = summary(&json, pass, "f32");
        assert_eq!(s["pairs"], 2);
        close(&s["epe"], pooled.0 / pooled.1 as f64, "pooled EPE");
        close(&s["epe_valid"], masked.0 / masked.1 as f64, "masked EPE");
    }
}

/// KITTI: frames of two sizes (padding at the bottom), ground truth with invalid pixels.
#[test]
fn kitti_layout_epe_per_image_and_fl_all_pooled_over_valid_pixels() {
    let dir = temp_dir("kitti");
    let training = dir.join("training");
    let sizes = [(130u32, 125u32), (140, 122)];
    let mut per_image = Vec::new();
    let (mut outliers, mut valid) = (0, 0);
    for (i, &(w, h)) in sizes.iter().enumerate() {
        let (dx, dy) = (5.0 + i as f32, -2.0);
        let frame1 = training.join(format!("image_2/{i:06}_10.png"));
        let frame2 = training.join(format!("image_2/{i:06}_11.png"));
        save_frame(&frame1, w, h, 0.0, 0.0, i as u32);
        save_frame(&frame2, w, h, dx, dy, i as u32);
        let (w, h) = (w as usize, h as usize);
        let gt = FlowMap {
            width: w,
            height: h,
            uv: gt_flow(w, h, dx, dy),
            // Sparse, like KITTI's: the top rows and every fifth pixel unknown.
            valid: (0..w * h).map(|k| k / w >= 20 && k % 5 != 0).collect(),
        };
        let gt_path = training.join(format!("flow_occ/{i:06}_10.png"));
        formats::kitti::write(create(&gt_path), &gt).unwrap();
        let gt = formats::kitti::read(&gt_path).unwrap(); // the 1/64 px steps the file holds
        let flow = flow_of(&frame1, &frame2, &["--iters", "1", "--pad", "kitti"]);
        let (epe, out, _, n) = sums(&flow, &gt);
        per_image.push(epe / n as f64);
        outliers += out;
        valid += n;
    }
    let (_, json) = eval(
        &dir,
        &["--dataset", "kitti", dir.to_str().unwrap(), "--iters", "1"],
    );
    assert_eq!(json["pad"], "kitti");
    for (i, epe) in per_image.iter().enumerate() {
        let p = pair(&json, "kitti", &format!("{i:06}"));
        close(&p["profiles"]["f32"]["gt"]["epe"], *epe, "per-image EPE");
        assert_eq!(p["width"], sizes[i].0);
    }
    let s = summary(&json, "kitti", "f32");
    close(
        &s["epe"],
        per_image.iter().sum::<f64>() / 2.0,
        "mean of per-image EPEs",
    );
    close(
        &s["fl_all_percent"],
        100.0 * outliers as f64 / valid as f64,
        "Fl-all",
    );
    assert!(outliers > 0, "the test should see some outliers");
}

/// Middlebury: unknown ground truth (> 1e9) is left out of EPE and AE.
#[test]
fn middlebury_layout_epe_and_angular_error_over_known_pixels() {
    let dir = temp_dir("middlebury");
    let (w, h) = (128u32, 128u32);
    let mut expected = (0.0, 0.0, 0);
    let mut flows = Vec::new();
    for (s, scene) in ["Dimetrodon", "Venus"].into_iter().enumerate() {
        let (dx, dy) = (1.5 + s as f32, 0.5);
        let frame1 = dir.join(format!("other-data/{scene}/frame10.png"));
        let frame2 = dir.join(format!("other-data/{scene}/frame11.png"));
        save_frame(&frame1, w, h, 0.0, 0.0, 7 + s as u32);
        save_frame(&frame2, w, h, dx, dy, 7 + s as u32);
        let mut gt = gt_flow(w as usize, h as usize, dx, dy);
        for i in (0..gt.len() / 2).filter(|i| i % 7 == 3) {
            gt[2 * i] = 1e10;
            gt[2 * i + 1] = 1e10;
        }
        let gt_path = dir.join(format!("other-gt-flow/{scene}/flow10.flo"));
        csflow::flo::write(
            create(&gt_path),
            &gt,
            w as usize,
            h as usize,
            2 * w as usize,
        )
        .unwrap();
        let gt = formats::read_flow(&gt_path).unwrap();
        assert_eq!(
            gt.valid.iter().filter(|v| !**v).count(),
            (0..w * h).filter(|i| i % 7 == 3).count()
        );
        let flow = flow_of(&frame1, &frame2, &["--iters", "1"]);
        let (epe, _, ae, n) = sums(&flow, &gt);
        expected = (expected.0 + epe, expected.1 + ae, expected.2 + n);
        flows.push((epe / n as f64, ae / n as f64));
    }
    let (stdout, json) = eval(
        &dir,
        &[
            "--dataset",
            "middlebury",
            dir.to_str().unwrap(),
            "--iters",
            "1",
        ],
    );
    assert!(stdout.contains("AE deg"), "{stdout}");
    let p = pair(&json, "middlebury", "Venus");
    close(&p["profiles"]["f32"]["gt"]["epe"], flows[1].0, "Venus EPE");
    close(
        &p["profiles"]["f32"]["gt"]["angular_error_deg"],
        flows[1].1,
        "Venus AE",
    );
    let s = summary(&json, "middlebury", "f32");
    close(&s["epe"], expected.0 / expected.2 as f64, "EPE");
    close(
        &s["angular_error_deg"],
        expected.1 / expected.2 as f64,
        "AE",
    );
}

fn make_chairs(dir: &Path, labels: &str) {
    let (w, h) = (128u32, 128u32);
    for n in 1..=3 {
        let (dx, dy) = (n as f32, -(n as f32) / 2.0);
        save_frame(
            &dir.join(format!("data/{n:05}_img1.ppm")),
            w,
            h,
            0.0,
            0.0,
            n,
        );
        save_frame(&dir.join(format!("data/{n:05}_img2.ppm")), w, h, dx, dy, n);
        let gt = gt_flow(w as usize, h as usize, dx, dy);
        let path = dir.join(format!("data/{n:05}_flow.flo"));
        csflow::flo::write(&path, &gt, w as usize, h as usize, 2 * w as usize).unwrap();
    }
    std::fs::write(dir.join("FlyingChairs_train_val.txt"), labels).unwrap();
}

/// FlyingChairs: .ppm frames, the validation split by the split file.
#[test]
fn chairs_layout_validation_split_pooled_epe() {
    let dir = temp_dir("chairs");
    make_chairs(&dir, "1\n2\n2\n");
    let (_, json) = eval(
        &dir,
        &["--dataset", "chairs", dir.to_str().unwrap(), "--iters", "1"],
    );
    let (mut epe, mut n) = (0.0, 0);
    for name in ["00002", "00003"] {
        let p = |s: &str| dir.join(format!("data/{name}_{s}"));
        let flow = flow_of(&p("img1.ppm"), &p("img2.ppm"), &["--iters", "1"]);
        let (e, _, _, k) = sums(&flow, &formats::read_flow(&p("flow.flo")).unwrap());
        close(
            &pair(&json, "validation", name)["profiles"]["f32"]["gt"]["epe"],
            e / k as f64,
            name,
        );
        (epe, n) = (epe + e, n + k);
    }
    let s = summary(&json, "validation", "f32");
    assert_eq!(s["pairs"], 2);
    close(&s["epe"], epe / n as f64, "pooled EPE");
    let (_, all) = eval(
        &dir,
        &[
            "--dataset",
            "chairs",
            dir.to_str().unwrap(),
            "--iters",
            "1",
            "--split",
            "all",
            "--limit",
            "2",
        ],
    );
    assert_eq!(summary(&all, "all", "f32")["pairs"], 2);
}

/// A pair list with a disparity PFM, a KITTI PNG and no ground truth, through all three profiles.
#[test]
fn list_with_every_ground_truth_format_and_three_profiles() {
    let dir = temp_dir("list");
    let (w, h) = (128u32, 128u32);
    save_frame(&dir.join("left.png"), w, h, 0.0, 0.0, 3);
    save_frame(&dir.join("right.png"), w, h, -4.0, 0.0, 3);
    let disparity: Vec<f32> = (0..w * h)
        .map(|i| if i % 11 == 0 { f32::INFINITY } else { 4.0 })
        .collect();
    let map = formats::pfm::Pfm {
        width: w as usize,
        height: h as usize,
        channels: 1,
        data: disparity,
    };
    formats::pfm::write(&dir.join("disp.pfm"), &map).unwrap();
    save_frame(&dir.join("b1.png"), w, h, 0.0, 0.0, 4);
    save_frame(&dir.join("b2.png"), w, h, 2.0, 2.0, 4);
    let gt = FlowMap::dense(
        w as usize,
        h as usize,
        gt_flow(w as usize, h as usize, 2.0, 2.0),
    );
    formats::kitti::write(&dir.join("b_gt.png"), &gt).unwrap();
    let list = dir.join("pairs.txt");
    std::fs::write(
        &list,
        "# stereo as flow\nleft.png right.png disp.pfm\n\nb1.png b2.png b_gt.png\nb2.png b1.png\n",
    )
    .unwrap();
    let (stdout, json) = eval(
        &dir,
        &[
            "--dataset",
            "list",
            list.to_str().unwrap(),
            "--iters",
            "2",
            "--precision",
            "f32,f16,int8",
        ],
    );
    assert!(stdout.contains("EPE vs f32"), "{stdout}");
    let names = [
        ("left.png", "right.png", Some("disp.pfm")),
        ("b1.png", "b2.png", Some("b_gt.png")),
        ("b2.png", "b1.png", None),
    ];
    for (a, b, gt) in names {
        let p = pair(&json, "list", a);
        let iters = ["--iters", "2"];
        let f32_flow = flow_of(&dir.join(a), &dir.join(b), &iters);
        for precision in ["f32", "f16", "int8"] {
            let flow = match precision {
                "f32" => f32_flow.clone(),
                _ => flow_of(
                    &dir.join(a),
                    &dir.join(b),
                    &["--iters", "2", "--precision", precision],
                ),
            };
            let profile = &p["profiles"][precision];
            match gt {
                Some(g) => {
                    let (e, out, ae, n) = sums(&flow, &formats::read_flow(&dir.join(g)).unwrap());
                    close(&profile["gt"]["epe"], e / n as f64, "EPE");
                    close(
                        &profile["gt"]["fl_all_percent"],
                        100.0 * out as f64 / n as f64,
                        "Fl",
                    );
                    close(&profile["gt"]["angular_error_deg"], ae / n as f64, "AE");
                }
                None => assert!(profile["gt"].is_null()),
            }
            if precision == "f32" {
                assert!(profile["epe_vs_f32"].is_null());
            } else {
                let (e, _, _, n) = sums(
                    &flow,
                    &FlowMap::dense(w as usize, h as usize, f32_flow.clone()),
                );
                close(&profile["epe_vs_f32"], e / n as f64, "EPE vs f32");
                assert!(profile["time_s"].as_f64().unwrap() > 0.0);
            }
        }
    }
    assert_eq!(
        pair(&json, "list", "left.png")["valid_pixels"],
        (w * h) as u64 - (w * h).div_ceil(11) as u64
    );
    assert_eq!(summary(&json, "list", "int8")["pairs"], 3);
}

#[test]
fn wrong_roots_missing_and_mismatched_files_are_named() {
    let dir = temp_dir("errors");
    let root = dir.to_str().unwrap();
    let run = |args: &[&str]| {
        let mut all = vec!["eval", "--iters", "1", "--quiet"];
        all.extend_from_slice(args);
        let (ok, _, stderr) = csflow(&all);
        assert!(!ok, "{args:?} succeeded");
        stderr
    };
    let expect = |stderr: String, needles: &[&str]| {
        for needle in needles {
            assert!(stderr.contains(needle), "{needle:?} not in {stderr}");
        }
    };
    expect(
        run(&["--dataset", "sintel", root]),
        &[
            "training/clean is not a directory",
            "not an MPI-Sintel root",
        ],
    );
    expect(
        run(&["--dataset", "kitti", "/no/such/root"]),
        &["/no/such/root is not a directory"],
    );
    expect(
        run(&["--dataset", "middlebury", root]),
        &["other-data", "not a Middlebury root"],
    );

    // KITTI: a missing second frame, then a ground truth of the wrong size.
    let training = dir.join("kitti/training");
    save_frame(
        &training.join("image_2/000000_10.png"),
        128,
        128,
        0.0,
        0.0,
        0,
    );
    let gt = FlowMap::dense(130, 128, vec![0.0; 2 * 130 * 128]);
    formats::kitti::write(create(&training.join("flow_occ/000000_10.png")), &gt).unwrap();
    let kitti = dir.join("kitti");
    let kitti = kitti.to_str().unwrap();
    expect(
        run(&["--dataset", "kitti", kitti]),
        &["missing file", "000000_11.png"],
    );
    save_frame(
        &training.join("image_2/000000_11.png"),
        128,
        128,
        1.0,
        0.0,
        0,
    );
    expect(
        run(&["--dataset", "kitti", kitti]),
        &[
            "flow_occ/000000_10.png is 130x128",
            "000000_10.png is 128x128",
        ],
    );

    // Chairs: a missing ground truth; no split file.
    let chairs = dir.join("chairs");
    make_chairs(&chairs, "2\n2\n2\n");
    std::fs::remove_file(chairs.join("data/00002_flow.flo")).unwrap();
    expect(
        run(&["--dataset", "chairs", chairs.to_str().unwrap()]),
        &["missing file", "00002_flow.flo"],
    );
    std::fs::remove_file(chairs.join("FlyingChairs_train_val.txt")).unwrap();
    expect(
        run(&["--dataset", "chairs", chairs.to_str().unwrap()]),
        &["FlyingChairs_train_val.txt", "--split all"],
    );

    // Lists: a bad line; frames of different sizes; a frame too small for the network.
    let list = dir.join("list.txt");
    save_frame(&dir.join("a.png"), 128, 128, 0.0, 0.0, 1);
    save_frame(&dir.join("b.png"), 136, 128, 0.0, 0.0, 1);
    save_frame(&dir.join("tiny.png"), 64, 64, 0.0, 0.0, 1);
    for (text, needles) in [
        (
            "a.png a.png\nonly-one.png\n",
            vec!["list.txt:2", "expected FRAME1 FRAME2 [GT]"],
        ),
        (
            "a.png b.png\n",
            vec!["a.png and", "b.png: frames differ in size"],
        ),
        ("tiny.png tiny.png\n", vec!["tiny.png", "too small"]),
        ("a.png a.png gt.txt\n", vec!["missing file", "gt.txt"]),
    ] {
        std::fs::write(&list, text).unwrap();
        expect(
            run(&["--dataset", "list", list.to_str().unwrap()]),
            &needles,
        );
    }
    std::fs::write(&list, "a.png a.png\n").unwrap();
    expect(
        run(&[
            "--dataset",
            "list",
            list.to_str().unwrap(),
            "--json",
            "/no/such/dir/x.json",
        ]),
        &["cannot write /no/such/dir/x.json"],
    );
    expect(
        run(&["--dataset", "sintel", root, "--pass", "albedo"]),
        &["--pass albedo"],
    );
    expect(
        run(&["--dataset", "middlebury", root, "--split", "test"]),
        &["no splits"],
    );
}

#[test]
fn flow_writes_a_kitti_png_of_the_same_flow() {
    let dir = temp_dir("flow-kitti");
    let (flo, png) = (dir.join("f.flo"), dir.join("f_10.png"));
    let args = [
        "flow",
        "tests/fixtures/pairs/small_1.png",
        "tests/fixtures/pairs/small_2.png",
        "--iters",
        "1",
    ];
    let repo = env!("CARGO_MANIFEST_DIR");
    let with_repo = |a: &str| {
        if a.starts_with("tests/") {
            format!("{repo}/{a}")
        } else {
            a.to_string()
        }
    };
    let mut all: Vec<String> = args.iter().map(|a| with_repo(a)).collect();
    all.extend(
        [
            "-o",
            flo.to_str().unwrap(),
            "--kitti-png",
            png.to_str().unwrap(),
        ]
        .map(String::from),
    );
    let (ok, _, stderr) = csflow(&all.iter().map(String::as_str).collect::<Vec<_>>());
    assert!(ok, "{stderr}");
    let (_, _, flow) = csflow::flo::read(&flo).unwrap();
    let kitti = formats::kitti::read(&png).unwrap();
    assert!(kitti.valid.iter().all(|&v| v));
    for (a, b) in kitti.uv.iter().zip(&flow) {
        assert!((a - b).abs() <= 1.0 / 128.0 + 1e-6, "{a} against {b}");
    }
    let bare: Vec<&str> = all[..5].iter().map(String::as_str).collect();
    let (ok, _, stderr) = csflow(&bare);
    assert!(!ok && stderr.contains("no output"), "{stderr}");
}

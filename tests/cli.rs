//! The command line: the README's run command, and clear failures on bad input.

use std::path::{Path, PathBuf};
use std::process::Command;

fn csflow(args: &[&str]) -> (bool, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_csflow"))
        .args(args)
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .output()
        .unwrap();
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

fn temp(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("csflow-cli-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir.join(name)
}

fn save_rgb(path: &Path, w: u32, h: u32) {
    let pixels: Vec<u8> = (0..w * h * 3).map(|i| (i * 7 % 251) as u8).collect();
    image::save_buffer(path, &pixels, w, h, image::ColorType::Rgb8).unwrap();
}

#[test]
fn flow_on_the_sample_frames_writes_flo_and_png() {
    let (flo, png) = (temp("sample.flo"), temp("sample.png"));
    let (ok, stderr) = csflow(&[
        "flow",
        "examples/frame1.png",
        "examples/frame2.png",
        "-o",
        flo.to_str().unwrap(),
        "--png",
        png.to_str().unwrap(),
    ]);
    assert!(ok, "{stderr}");
    let (w, h, flow) = csflow::flo::read(&flo).unwrap();
    assert_eq!((w, h), (1024, 436));
    assert!(flow.iter().all(|v| v.is_finite()));
    let picture = image::open(&png).unwrap();
    assert_eq!((picture.width(), picture.height()), (1024, 436));
}

#[test]
fn bad_inputs_fail_with_a_message() {
    let (a, b, tiny) = (temp("a.png"), temp("b.png"), temp("tiny.png"));
    save_rgb(&a, 160, 144);
    save_rgb(&b, 168, 144);
    save_rgb(&tiny, 64, 64);
    let out = temp("x.flo");
    let out = out.to_str().unwrap();
    let cases: [(&[&str], &str); 5] = [
        (
            &["flow", a.to_str().unwrap(), b.to_str().unwrap(), "-o", out],
            "differ in size",
        ),
        (
            &["flow", "no/such.png", a.to_str().unwrap(), "-o", out],
            "cannot read image",
        ),
        (
            &[
                "flow",
                tiny.to_str().unwrap(),
                tiny.to_str().unwrap(),
                "-o",
                out,
            ],
            "too small",
        ),
        (
            &[
                "flow",
                a.to_str().unwrap(),
                a.to_str().unwrap(),
                "-o",
                out,
                "--model",
                "Cargo.toml",
            ],
            "model format",
        ),
        (
            &[
                "flow",
                a.to_str().unwrap(),
                a.to_str().unwrap(),
                "-o",
                out,
                "--iters",
                "0",
            ],
            "at least 1",
        ),
    ];
    for (args, expected) in cases {
        let (ok, stderr) = csflow(args);
        assert!(!ok, "{args:?} succeeded");
        assert!(stderr.contains(expected), "{args:?}: {stderr}");
    }
}

#[test]
fn every_precision_runs_on_the_bundled_model() {
    for precision in ["f16", "int8"] {
        let flo = temp(&format!("small-{precision}.flo"));
        let (ok, stderr) = csflow(&[
            "flow",
            "tests/fixtures/pairs/small_1.png",
            "tests/fixtures/pairs/small_2.png",
            "-o",
            flo.to_str().unwrap(),
            "--precision",
            precision,
        ]);
        assert!(ok, "{precision}: {stderr}");
        let (_, _, flow) = csflow::flo::read(&flo).unwrap();
        assert!(flow.iter().all(|v| v.is_finite()), "{precision}");
    }
}

#[test]
fn quantize_writes_a_model_and_rejects_bad_calibration() {
    let out = temp("quantized.safetensors");
    let (ok, stderr) = csflow(&[
        "quantize",
        "--calib",
        "tests/fixtures/pairs/small_1.png,tests/fixtures/pairs/small_2.png",
        "--iters",
        "1",
        "-o",
        out.to_str().unwrap(),
    ]);
    assert!(ok, "{stderr}");
    let model = csflow::Model::from_file(&out).unwrap();
    assert!(model.info().precisions.contains(&csflow::Precision::Int8));
    let odd = temp("odd-calibration");
    std::fs::create_dir_all(&odd).unwrap();
    save_rgb(&odd.join("only.png"), 160, 128);
    for (calib, needle) in [
        (odd.to_str().unwrap(), "even, non-zero count"),
        (
            "tests/fixtures/pairs/small_1.png",
            "not a directory nor FRAME1,FRAME2",
        ),
        ("missing1.png,missing2.png", "cannot read image"),
    ] {
        let (ok, stderr) = csflow(&["quantize", "--calib", calib, "-o", out.to_str().unwrap()]);
        assert!(!ok && stderr.contains(needle), "--calib {calib}: {stderr}");
    }
}

#[test]
fn video_writes_one_flo_per_pair_equal_to_flow() {
    let dir = temp("video-frames");
    std::fs::create_dir_all(&dir).unwrap();
    for (k, name) in ["small_1", "small_2", "small_1"].iter().enumerate() {
        std::fs::copy(
            format!("tests/fixtures/pairs/{name}.png"),
            dir.join(format!("f{k}.png")),
        )
        .unwrap();
    }
    let out = temp("video-out");
    let (ok, stderr) = csflow(&[
        "video",
        dir.to_str().unwrap(),
        "-o",
        out.to_str().unwrap(),
        "--iters",
        "2",
        "--precision",
        "int8",
        "--confidence",
        "--png",
    ]);
    assert!(ok, "{stderr}");
    let mut names: Vec<String> = std::fs::read_dir(&out)
        .unwrap()
        .map(|e| e.unwrap().file_name().into_string().unwrap())
        .collect();
    names.sort();
    assert_eq!(
        names,
        [
            "pair_00000.flo",
            "pair_00000.png",
            "pair_00000_backward.flo",
            "pair_00000_valid.png",
            "pair_00001.flo",
            "pair_00001.png",
            "pair_00001_backward.flo",
            "pair_00001_valid.png"
        ]
    );
    let pair = temp("video-pair.flo");
    let (ok, stderr) = csflow(&[
        "flow",
        "tests/fixtures/pairs/small_2.png",
        "tests/fixtures/pairs/small_1.png",
        "-o",
        pair.to_str().unwrap(),
        "--iters",
        "2",
        "--precision",
        "int8",
    ]);
    assert!(ok, "{stderr}");
    let read = |p: &Path| std::fs::read(p).unwrap();
    assert_eq!(read(&out.join("pair_00001.flo")), read(&pair));
    assert_eq!(read(&out.join("pair_00000_backward.flo")), read(&pair));

    let (big, one) = (temp("video-big.png"), temp("video-one"));
    save_rgb(&big, 168, 128);
    let (ok, stderr) = csflow(&[
        "video",
        "tests/fixtures/pairs/small_1.png",
        big.to_str().unwrap(),
        "-o",
        one.to_str().unwrap(),
    ]);
    assert!(
        !ok && stderr.contains("168x128") && stderr.contains("160x128"),
        "{stderr}"
    );
    let (ok, stderr) = csflow(&[
        "video",
        "tests/fixtures/pairs/small_1.png",
        "-o",
        one.to_str().unwrap(),
    ]);
    assert!(!ok && stderr.contains("at least two frames"), "{stderr}");
}

#[test]
fn bench_rounds_report_every_profile_in_every_round() {
    let out = Command::new(env!("CARGO_BIN_EXE_csflow"))
        .args([
            "bench",
            "--width",
            "128",
            "--height",
            "128",
            "--iters",
            "2",
            "--runs",
            "1",
            "--rounds",
            "2",
            "--precision",
            "f32,f16",
        ])
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    for name in ["f32", "f16"] {
        let prefix = format!("{name} s/frame by round:");
        let line = stdout
            .lines()
            .find_map(|l| l.trim_start().strip_prefix(prefix.as_str()))
            .unwrap_or_else(|| panic!("no {prefix:?} line in {stdout}"));
        assert_eq!(line.split(',').count(), 2, "{line}");
    }
    let json = stdout.lines().last().unwrap();
    assert_eq!(json.matches("\"round_medians\":[").count(), 2, "{json}");
    // f32 against itself, round by round.
    assert!(json.contains("\"speed\":1.000000,"), "{json}");
}

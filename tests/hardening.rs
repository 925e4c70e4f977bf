//! Bounded work and memory for any input (issue 15): each probe that once hung, panicked, wrapped or
//! was accepted silently, now answered with the error that names it.

use csflow::limits::{MAX_ITERS, MAX_MODEL_BYTES, MAX_SIDE, MAX_THREADS};
use csflow::{Error, FlowOutput, Image, Model, PixelFormat, Precision, Session, SessionOptions};
use rayon::prelude::*;
use safetensors::tensor::TensorView;
use safetensors::SafeTensors;
use std::collections::HashMap;
use std::panic::{catch_unwind, AssertUnwindSafe};

type Tensors = HashMap<String, (safetensors::Dtype, Vec<usize>, Vec<u8>)>;

/// The bundled model's tensors and metadata, to edit and write back.
fn bundled_parts() -> (Tensors, HashMap<String, String>) {
    let bytes = csflow::bundled_model_bytes().expect("bundled model");
    let file = SafeTensors::deserialize(bytes).unwrap();
    let (_, header) = SafeTensors::read_metadata(bytes).unwrap();
    let tensors = file
        .tensors()
        .into_iter()
        .map(|(n, v)| (n, (v.dtype(), v.shape().to_vec(), v.data().to_vec())))
        .collect();
    (tensors, header.metadata().clone().unwrap_or_default())
}

fn write(tensors: &Tensors, metadata: &HashMap<String, String>) -> Vec<u8> {
    let views: Vec<(String, TensorView)> = tensors
        .iter()
        .map(|(n, (d, s, b))| (n.clone(), TensorView::new(*d, s.clone(), b).unwrap()))
        .collect();
    safetensors::serialize(views, &Some(metadata.clone())).unwrap()
}

fn f32s(bytes: &[u8]) -> Vec<f32> {
    bytes
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes(b.try_into().unwrap()))
        .collect()
}

fn set_f32s(bytes: &mut Vec<u8>, values: &[f32]) {
    *bytes = values.iter().flat_map(|v| v.to_le_bytes()).collect();
}

#[track_caller]
fn model_format(bytes: &[u8], needles: &[&str]) {
    match Model::from_bytes(bytes) {
        Err(Error::ModelFormat(m)) => {
            for n in needles {
                assert!(m.contains(n), "message {m:?} does not mention {n:?}");
            }
        }
        Err(e) => panic!("expected a model format error, got {e}"),
        Ok(_) => panic!("accepted a model that should be rejected ({needles:?})"),
    }
}

fn gray(w: usize, h: usize, seed: u32) -> Vec<u8> {
    (0..w * h)
        .map(|i| ((i as u32).wrapping_mul(2654435761).wrapping_add(seed) >> 24) as u8)
        .collect()
}

#[test]
fn default_iters_beyond_the_limit_is_a_model_format_error() {
    let (tensors, mut meta) = bundled_parts();
    for bad in [
        "1000000".to_string(),
        u64::MAX.to_string(),
        (MAX_ITERS + 1).to_string(),
    ] {
        meta.insert("default_iters".into(), bad.clone());
        model_format(&write(&tensors, &meta), &["default_iters", &bad]);
    }
    meta.insert("default_iters".into(), MAX_ITERS.to_string());
    let model = Model::from_bytes(&write(&tensors, &meta)).unwrap();
    assert_eq!(model.info().default_iters, MAX_ITERS);
}

#[test]
fn options_beyond_their_limits_are_invalid_arguments() {
    let model = Model::bundled().unwrap();
    let base = SessionOptions {
        max_width: 160,
        max_height: 160,
        threads: 1,
        ..Default::default()
    };
    let cases = [
        (
            SessionOptions {
                iters: 100_000,
                ..base
            },
            "iters 100000",
        ),
        (
            SessionOptions {
                iters: u32::MAX as usize,
                ..base
            },
            "iters",
        ),
        (
            SessionOptions {
                threads: 1000,
                ..base
            },
            "threads 1000",
        ),
        (
            SessionOptions {
                threads: MAX_THREADS + 1,
                ..base
            },
            "threads",
        ),
        (
            SessionOptions {
                max_width: usize::MAX,
                max_height: usize::MAX,
                ..base
            },
            "max size",
        ),
        (
            SessionOptions {
                max_width: 1 << 30,
                max_height: 1 << 30,
                ..base
            },
            "max size",
        ),
        (
            SessionOptions {
                max_width: MAX_SIDE + 1,
                ..base
            },
            "max size",
        ),
    ];
    for (options, needle) in cases {
        for result in [
            options.arena_bytes().map(|_| ()),
            Session::new(&model, options).map(|_| ()),
        ] {
            match result {
                Err(Error::InvalidArgument(m)) => assert!(m.contains(needle), "{m}"),
                other => panic!("{options:?}: expected an invalid argument, got {other:?}"),
            }
        }
    }
    // The largest allowed sides plan without overflow (the session itself would need ~30 GiB).
    let widest = SessionOptions {
        max_width: MAX_SIDE,
        max_height: MAX_SIDE,
        ..base
    };
    assert!(widest.arena_bytes().unwrap() > 1 << 30);
}

#[test]
fn a_cancelled_run_returns_cancelled_and_the_session_stays_usable() {
    let model = Model::bundled().unwrap();
    let (w, h) = (320, 256);
    let options = SessionOptions {
        max_width: w,
        max_height: h,
        threads: 1,
        iters: MAX_ITERS,
        ..Default::default()
    };
    let mut session = Session::new(&model, options).unwrap();
    let (a, b) = (gray(w, h, 1), gray(w, h, 7));
    let (a, b) = (
        Image::packed(&a, w, h, PixelFormat::Gray8).unwrap(),
        Image::packed(&b, w, h, PixelFormat::Gray8).unwrap(),
    );
    let mut flow = vec![0f32; w * h * 2];
    let handle = session.cancel_handle();
    // Nothing runs: a cancel now is not remembered.
    assert!(!handle.cancel());
    let started = std::time::Instant::now();
    let result = std::thread::scope(|scope| {
        scope.spawn(|| {
            while !handle.cancel() {
                std::thread::sleep(std::time::Duration::from_millis(5));
            }
        });
        session.run(&a, &b, &mut FlowOutput::dense(&mut flow, w))
    });
    match result {
        Err(Error::Cancelled(m)) => assert!(m.contains("cancelled"), "{m}"),
        other => panic!("expected a cancelled run, got {other:?}"),
    }
    // 100 iterations at this size take tens of seconds; a cancel stops within one.
    assert!(started.elapsed() < std::time::Duration::from_secs(10));
    let mut again = vec![0f32; w * h * 2];
    let quick = SessionOptions {
        iters: 1,
        ..options
    };
    let mut fresh = Session::new(&model, quick).unwrap();
    fresh
        .run(&a, &b, &mut FlowOutput::dense(&mut again, w))
        .unwrap();
    let mut reused = Session::new(&model, quick).unwrap();
    reused.cancel_handle().cancel();
    reused
        .run(&a, &b, &mut FlowOutput::dense(&mut flow, w))
        .unwrap();
    assert_eq!(flow, again, "a cancel between runs changed the next run");
}

#[test]
fn an_engine_panic_poisons_the_session() {
    let model = Model::bundled().unwrap();
    let (w, h) = (128, 128);
    let options = SessionOptions {
        max_width: w,
        max_height: h,
        threads: 1,
        iters: 1,
        ..Default::default()
    };
    let mut session = Session::new(&model, options).unwrap();
    let a = gray(w, h, 3);
    let a = Image::packed(&a, w, h, PixelFormat::Gray8).unwrap();
    let mut flow = vec![0f32; w * h * 2];
    csflow::testing::panic_on_next_run(&mut session);
    match session.run(&a, &a, &mut FlowOutput::dense(&mut flow, w)) {
        Err(Error::Internal(m)) => assert!(m.contains("now poisoned"), "{m}"),
        other => panic!("expected an internal error, got {other:?}"),
    }
    match session.run(&a, &a, &mut FlowOutput::dense(&mut flow, w)) {
        Err(Error::SessionPoisoned(m)) => assert!(m.contains("earlier run"), "{m}"),
        other => panic!("expected a poisoned session, got {other:?}"),
    }
}

#[test]
fn model_files_are_checked_before_they_are_read() {
    let dir = std::env::temp_dir().join(format!("csflow-hardening-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    // A sparse 4 GiB file: refused by its size, not read.
    let big = dir.join("zeros.safetensors");
    std::fs::File::create(&big)
        .unwrap()
        .set_len(4 << 30)
        .unwrap();
    match Model::from_file(&big) {
        Err(Error::ModelFormat(m)) => {
            assert!(m.contains("may hold (268435456 bytes)"), "{m}")
        }
        other => panic!("expected a model format error, got {:?}", other.err()),
    }
    std::fs::remove_file(&big).unwrap();
    // An endless stream: refused after its 8-byte header length.
    if std::path::Path::new("/dev/zero").exists() {
        match Model::from_file("/dev/zero") {
            Err(Error::ModelFormat(m)) => assert!(m.contains("JSON header"), "{m}"),
            other => panic!("expected a model format error, got {:?}", other.err()),
        }
    }
    let bundled = csflow::bundled_model_bytes().unwrap();
    let cut = bundled.len() - 1000;
    let message = format!(
        "file ends at byte {cut}, its safetensors header says the tensor data ends at byte {}",
        bundled.len()
    );
    model_format(&bundled[..cut], &[&message]);
    let truncated = dir.join("truncated.safetensors");
    std::fs::write(&truncated, &bundled[..cut]).unwrap();
    match Model::from_file(&truncated) {
        Err(Error::ModelFormat(m)) => assert!(m.contains(&message), "{m}"),
        other => panic!("expected a model format error, got {:?}", other.err()),
    }
    std::fs::remove_dir_all(&dir).unwrap();
    assert!(bundled.len() < MAX_MODEL_BYTES);
}

#[test]
fn silent_acceptances_are_now_errors() {
    let (tensors, meta) = bundled_parts();
    // A negative BatchNorm variance.
    let mut t = tensors.clone();
    let var = t.get_mut("cnet.norm1.running_var").unwrap();
    assert_eq!(
        var.0,
        safetensors::Dtype::F16,
        "the bundled model stores f16"
    );
    var.2[10..12].copy_from_slice(&half::f16::from_f32(-0.5).to_le_bytes());
    model_format(
        &write(&t, &meta),
        &["cnet.norm1.running_var", "negative variance", "index 5"],
    );
    // An int8 entry for a layer the network does not have.
    let mut t = tensors.clone();
    let scale = t["int8.fnet.conv1.scale"].clone();
    t.insert("int8.fnet.conv9.scale".into(), scale);
    let codes = t["int8.fnet.conv1.codes"].clone();
    t.insert("int8.fnet.conv9.codes".into(), codes);
    let bias = t["int8.fnet.conv1.bias"].clone();
    t.insert("int8.fnet.conv9.bias".into(), bias);
    model_format(&write(&t, &meta), &["fnet.conv9", "not a layer"]);
    let mut t = tensors.clone();
    let point = t["int8.point.cnet.inp"].clone();
    t.insert("int8.point.cnet.nowhere".into(), point);
    model_format(
        &write(&t, &meta),
        &["int8.point.cnet.nowhere", "not a quantization point"],
    );
    // A duplicate key in the JSON header: the second "dtype" of the first tensor.
    let bytes = write(&tensors, &meta);
    let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let header = std::str::from_utf8(&bytes[8..8 + n]).unwrap();
    let doubled = header.replacen("\"dtype\":", "\"dtype\":\"F32\",\"dtype\":", 1);
    let mut edited = (doubled.len() as u64).to_le_bytes().to_vec();
    edited.extend_from_slice(doubled.as_bytes());
    edited.extend_from_slice(&bytes[8 + n..]);
    model_format(&edited, &["duplicate key \"dtype\""]);
}

/// Every int8 scale set to an extreme but positive, finite value: loading either rejects the file
/// naming the tensor, layer or point, or gives a model whose int8 profile runs; it never panics. The
/// far extremes are refused as implausible while parsing; the edges of the plausible range
/// (`SCALE_RANGE`) reach the requantization checks of the layers that use them.
#[test]
fn extreme_int8_scales_are_rejected_by_name_or_harmless() {
    let (tensors, meta) = bundled_parts();
    let mut names: Vec<&String> = tensors
        .keys()
        .filter(|n| n.starts_with("int8.") && !n.ends_with(".codes") && !n.ends_with(".bias"))
        .collect();
    names.sort();
    let (w, h) = (128, 128);
    let frame = gray(w, h, 11);
    let image = Image::packed(&frame, w, h, PixelFormat::Gray8).unwrap();
    let cases: Vec<(&String, f32)> = names
        .into_iter()
        .flat_map(|n| [1e-30f32, 1e30, 1e-12, 1e7].map(|e| (n, e)))
        .collect();
    let outcomes: Vec<bool> = cases
        .par_iter()
        .map(|&(name, extreme)| {
            let mut t = tensors.clone();
            let entry = t.get_mut(name).unwrap();
            let mut values = f32s(&entry.2);
            values[0] = extreme;
            set_f32s(&mut entry.2, &values);
            let bytes = write(&t, &meta);
            let loaded = catch_unwind(|| Model::from_bytes(&bytes))
                .unwrap_or_else(|_| panic!("{name} = {extreme}: loading panicked"));
            let layer = name.trim_start_matches("int8.").trim_end_matches(".scale");
            match loaded {
                Err(Error::ModelFormat(m)) => {
                    assert!(m.contains(layer), "{name} = {extreme}: {m}");
                    true
                }
                Err(e) => panic!("{name} = {extreme}: {e}"),
                Ok(model) => {
                    let options = SessionOptions {
                        max_width: w,
                        max_height: h,
                        threads: 1,
                        iters: 1,
                        precision: Precision::Int8,
                        ..Default::default()
                    };
                    let mut flow = vec![0f32; w * h * 2];
                    catch_unwind(AssertUnwindSafe(|| {
                        let mut s = Session::new(&model, options).unwrap();
                        s.run(&image, &image, &mut FlowOutput::dense(&mut flow, w))
                            .unwrap();
                    }))
                    .unwrap_or_else(|_| panic!("{name} = {extreme}: the int8 run panicked"));
                    false
                }
            }
        })
        .collect();
    let rejected = outcomes.iter().filter(|r| **r).count();
    let accepted = outcomes.len() - rejected;
    println!("extreme int8 scales: {rejected} rejected by name, {accepted} loaded and ran");
    assert!(rejected > 0);
}

#[test]
fn a_model_built_for_some_precisions_refuses_the_others_by_name() {
    let bytes = csflow::bundled_model_bytes().unwrap();
    let model = Model::from_bytes_for(bytes, &[Precision::Int8]).unwrap();
    assert_eq!(model.info().precisions, vec![Precision::Int8]);
    let options = SessionOptions {
        max_width: 128,
        max_height: 128,
        threads: 1,
        ..Default::default()
    };
    match Session::new(&model, options) {
        Err(Error::Unsupported(m)) => assert!(m.contains("loaded without its F32 network"), "{m}"),
        other => panic!("expected unsupported, got {:?}", other.err()),
    }
    let int8 = SessionOptions {
        precision: Precision::Int8,
        ..options
    };
    Session::new(&model, int8).unwrap();
}

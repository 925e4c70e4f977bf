//! Layers kept out of int8 by `csflow quantize`'s sensitivity search: the choice is written to the int8
//! section (`int8.float.LAYER`) and the metadata, deterministically; the runtime honours it (the flow
//! changes, and stays bit-identical across ISA paths); a damaged entry is rejected by name. The feature
//! encoder, kept in f32 only when asked, brings the int8 flow closer to f32's in an arena sized for it.

use csflow::{quantize, FlowOutput, Isa, Model, Precision, QuantizeOptions};
use csflow::{Session, SessionOptions};
use safetensors::SafeTensors;

mod common;

use common::{pair, rgb as image};

const CONVF1: &str = "update_block.encoder.convf1";

/// The bundled model calibrated on the small pair, with the search aiming at `target`.
fn calibrated(target: (f64, f64)) -> Vec<u8> {
    calibrated_with(target, false)
}

/// `calibrated`, the search allowed to keep the feature encoder in f32 or not.
fn calibrated_with(target: (f64, f64), float_features: bool) -> Vec<u8> {
    let f = pair("small");
    let options = QuantizeOptions {
        // At 4 iterations each candidate in turn lowers this pair's error (at 2, neither does, and the
        // search keeps none).
        iters: 4,
        pad_mode: Default::default(),
        threads: 2,
        max_isa: None,
        clip: 1e-4,
        description: "small".into(),
        target,
        float_features,
    };
    quantize(
        csflow::bundled_model_bytes().unwrap(),
        &[(image(&f.0), image(&f.1))],
        &options,
    )
    .unwrap()
}

fn int8_flow(bytes: &[u8], max_isa: Option<Isa>) -> Vec<f32> {
    flow(bytes, Precision::Int8, max_isa)
}

fn options(precision: Precision, max_isa: Option<Isa>) -> SessionOptions {
    let f = pair("small");
    SessionOptions {
        max_width: f.0.width() as usize,
        max_height: f.0.height() as usize,
        iters: 2,
        threads: 2,
        precision,
        max_isa,
        ..Default::default()
    }
}

fn flow(bytes: &[u8], precision: Precision, max_isa: Option<Isa>) -> Vec<f32> {
    let f = pair("small");
    let (w, h) = (f.0.width() as usize, f.0.height() as usize);
    let model = Model::from_bytes_for(bytes, &[precision]).unwrap();
    let options = options(precision, max_isa);
    let mut out = vec![0f32; w * h * 2];
    Session::new(&model, options)
        .unwrap()
        .run(
            &image(&f.0),
            &image(&f.1),
            &mut FlowOutput::dense(&mut out, w),
        )
        .unwrap();
    out
}

fn has_float_entry(bytes: &[u8]) -> bool {
    has_entry(bytes, CONVF1)
}

fn has_entry(bytes: &[u8], layer: &str) -> bool {
    let file = SafeTensors::deserialize(bytes).unwrap();
    let found = file
        .names()
        .iter()
        .any(|n| **n == format!("int8.float.{layer}"));
    found
}

fn mean_epe(a: &[f32], b: &[f32]) -> f64 {
    let sum: f64 = a
        .chunks(2)
        .zip(b.chunks(2))
        .map(|(p, q)| ((p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2)).sqrt() as f64)
        .sum();
    sum / (a.len() / 2) as f64
}

#[test]
fn a_float_feature_encoder_is_kept_only_when_asked_and_brings_int8_closer_to_f32() {
    let kept = calibrated_with((0.0, 0.0), true);
    assert!(
        has_entry(&kept, "fnet"),
        "the search did not keep the feature encoder"
    );
    assert!(!has_entry(&calibrated((0.0, 0.0)), "fnet"));
    let all_int8 = calibrated((f64::INFINITY, f64::INFINITY));
    let reference = flow(&kept, Precision::F32, None);
    let (with, without) = (int8_flow(&kept, None), int8_flow(&all_int8, None));
    let (e_with, e_without) = (mean_epe(&reference, &with), mean_epe(&reference, &without));
    eprintln!(
        "int8 EPE against f32: {e_with:.4} px with the f32 feature encoder, {e_without:.4} without"
    );
    assert!(
        e_with < 0.8 * e_without,
        "EPE against f32 {e_with} with the float encoder, {e_without} without"
    );
    // The arena has room for the f32 encoder; options alone give enough for any model.
    let int8 = options(Precision::Int8, None);
    let lean = Model::from_bytes(&all_int8).unwrap();
    let model = Model::from_bytes(&kept).unwrap();
    let (small, large) = (
        int8.arena_bytes_for(&lean).unwrap(),
        int8.arena_bytes_for(&model).unwrap(),
    );
    assert!(small < large && large <= int8.arena_bytes().unwrap());
    assert_eq!(Session::new(&model, int8).unwrap().arena_bytes(), large);
    // The report lists of the encoder only its quantized output, whose error is the codes' rounding.
    let f = pair("small");
    let report = csflow::quantization_report(&model, &image(&f.0), &image(&f.1), int8).unwrap();
    let features: Vec<_> = report
        .points
        .iter()
        .filter(|p| p.name.starts_with("fnet."))
        .collect();
    assert!(
        features.len() == 1 && features[0].name == "fnet.conv2" && features[0].first < 0.02,
        "{features:?}"
    );
    // Each ISA path's own f32 rounding reaches the features' codes: close, not bit-identical.
    for isa in [Isa::Scalar, Isa::Avx2] {
        let other = int8_flow(&kept, Some(isa));
        let e = mean_epe(&with, &other);
        assert!(e < 0.05, "{isa:?}: {e} px from the widest path");
    }
}

#[test]
fn the_search_keeps_layers_out_of_int8_deterministically_and_the_runtime_honours_it() {
    // A target no int8 network meets: the search keeps layers in f32 while one lowers the error.
    let kept = calibrated((0.0, 0.0));
    assert!(
        kept == calibrated((0.0, 0.0)),
        "same calibration, different bytes"
    );
    assert!(has_float_entry(&kept));
    let model = Model::from_bytes(&kept).unwrap();
    let log = &model.info().metadata["int8_float_layers"];
    assert!(
        log.contains(&format!("+ {CONVF1} in f32")) && log.contains("not met"),
        "{log}"
    );
    // A target every network meets: nothing is kept out.
    let all_int8 = calibrated((f64::INFINITY, f64::INFINITY));
    assert!(!has_float_entry(&all_int8));
    let (a, b) = (int8_flow(&kept, None), int8_flow(&all_int8, None));
    assert!(a != b, "the kept layer made no difference to the int8 flow");
    assert!(a.iter().all(|v| v.is_finite()));
    for isa in [Isa::Scalar, Isa::Avx2] {
        assert!(
            int8_flow(&kept, Some(isa)) == a,
            "mixed int8 differs on {isa:?}"
        );
    }
}

#[test]
fn a_damaged_float_entry_is_rejected_by_name() {
    let kept = calibrated((0.0, 0.0));
    let name = format!("int8.float.{CONVF1}");
    let file = SafeTensors::deserialize(&kept).unwrap();
    let view = file.tensor(&name).unwrap();
    let start = view.data().as_ptr() as usize - kept.as_ptr() as usize;
    let mut damaged = kept.clone();
    damaged[start..start + 4].copy_from_slice(&16f32.to_le_bytes());
    let err = Model::from_bytes(&damaged).err().expect("accepted");
    assert!(err.to_string().contains(&name), "{err}");
}

/// Found by fuzzing: a bias near i32::MIN overflowed when a convolution subtracted its zero-point sums.
#[test]
fn an_int8_bias_beyond_the_limit_is_rejected_by_name() {
    let bytes = csflow::bundled_model_bytes().unwrap();
    let name = "int8.cnet.conv1.bias";
    let file = SafeTensors::deserialize(bytes).unwrap();
    let start = file.tensor(name).unwrap().data().as_ptr() as usize - bytes.as_ptr() as usize;
    let mut damaged = bytes.to_vec();
    damaged[start..start + 4].copy_from_slice(&i32::MIN.to_le_bytes());
    let err = Model::from_bytes(&damaged).err().expect("accepted");
    assert!(err.to_string().contains(name), "{err}");
}

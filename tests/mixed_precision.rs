//! Layers kept out of int8 by `csflow quantize`'s sensitivity search: the choice is written to the int8
//! section (`int8.float.LAYER`) and the metadata, deterministically; the runtime honours it (the flow
//! changes, and stays bit-identical across ISA paths); a damaged entry is rejected by name.

use csflow::{quantize, FlowOutput, Isa, Model, Precision, QuantizeOptions};
use csflow::{Session, SessionOptions};
use safetensors::SafeTensors;

mod common;

use common::{pair, rgb as image};

const CONVF1: &str = "update_block.encoder.convf1";

/// The bundled model calibrated on the small pair, with the search aiming at `target`.
fn calibrated(target: (f64, f64)) -> Vec<u8> {
    let f = pair("small");
    let options = QuantizeOptions {
        iters: 2,
        pad_mode: Default::default(),
        threads: 2,
        max_isa: None,
        clip: 1e-4,
        description: "small".into(),
        target,
    };
    quantize(
        csflow::bundled_model_bytes().unwrap(),
        &[(image(&f.0), image(&f.1))],
        &options,
    )
    .unwrap()
}

fn int8_flow(bytes: &[u8], max_isa: Option<Isa>) -> Vec<f32> {
    let f = pair("small");
    let (w, h) = (f.0.width() as usize, f.0.height() as usize);
    let model = Model::from_bytes_for(bytes, &[Precision::Int8]).unwrap();
    let options = SessionOptions {
        max_width: w,
        max_height: h,
        iters: 2,
        threads: 2,
        precision: Precision::Int8,
        max_isa,
        ..Default::default()
    };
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
    let file = SafeTensors::deserialize(bytes).unwrap();
    let found = file
        .names()
        .iter()
        .any(|n| **n == format!("int8.float.{CONVF1}"));
    found
}

#[test]
fn the_search_keeps_layers_out_of_int8_deterministically_and_the_runtime_honours_it() {
    // A target no int8 network meets: every candidate is kept in f32.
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

//! `csflow quantize` and the int8 section of a model file: calibration is deterministic, the quantized
//! model loads and runs, a wrong scale in the file is caught by the tolerance used in `profiles.rs`,
//! a damaged section is rejected with a message naming the tensor, and a per-channel point stored as
//! one quantization (older files) serves all its channels.

mod common;

use common::{pair, rgb as image};
use csflow::{quantize, FlowOutput, Model, Precision, QuantizeOptions, Session, SessionOptions};
use safetensors::tensor::TensorView;
use safetensors::SafeTensors;
use std::collections::HashMap;

/// The profiles test's limits on EPE(int8, f32) for the small procedural pair (`INT8_SMALL_PAIR` there):
/// mean and 99th percentile.
const INT8_MEAN_EPE: f64 = 0.2;
const INT8_P99_EPE: f64 = 0.8;

fn flow(
    model: &Model,
    precision: Precision,
    frames: &(image::RgbImage, image::RgbImage),
) -> Vec<f32> {
    let (w, h) = (frames.0.width() as usize, frames.0.height() as usize);
    let options = SessionOptions {
        max_width: w,
        max_height: h,
        threads: 2,
        precision,
        ..Default::default()
    };
    let mut session = Session::new(model, options).unwrap();
    let mut out = vec![0f32; w * h * 2];
    session
        .run(
            &image(&frames.0),
            &image(&frames.1),
            &mut FlowOutput::dense(&mut out, w),
        )
        .unwrap();
    out
}

fn epes(a: &[f32], b: &[f32]) -> Vec<f64> {
    (0..a.len() / 2)
        .map(|p| {
            let (du, dv) = (a[2 * p] - b[2 * p], a[2 * p + 1] - b[2 * p + 1]);
            ((du * du + dv * dv) as f64).sqrt()
        })
        .collect()
}

fn mean_epe(a: &[f32], b: &[f32]) -> f64 {
    let e = epes(a, b);
    e.iter().sum::<f64>() / e.len() as f64
}

fn p99_epe(a: &[f32], b: &[f32]) -> f64 {
    let mut e = epes(a, b);
    e.sort_by(f64::total_cmp);
    e[(e.len() - 1) * 99 / 100]
}

/// The bundled model with `f` applied to the values of f32 tensor `name`.
fn edited(name: &str, f: impl Fn(&mut [f32])) -> Vec<u8> {
    reshaped(name, |shape, values| {
        f(values);
        shape.to_vec()
    })
}

/// The bundled model with f32 tensor `name` replaced: `f` edits its values in place (it may resize
/// them) and returns the new shape.
fn reshaped(name: &str, f: impl Fn(&[usize], &mut Vec<f32>) -> Vec<usize>) -> Vec<u8> {
    let bytes = csflow::bundled_model_bytes().expect("bundled model");
    let file = SafeTensors::deserialize(bytes).unwrap();
    let (_, header) = SafeTensors::read_metadata(bytes).unwrap();
    let mut data: HashMap<String, (safetensors::Dtype, Vec<usize>, Vec<u8>)> = file
        .tensors()
        .into_iter()
        .map(|(n, v)| (n, (v.dtype(), v.shape().to_vec(), v.data().to_vec())))
        .collect();
    let entry = data
        .get_mut(name)
        .unwrap_or_else(|| panic!("no tensor {name}"));
    let mut values: Vec<f32> = entry
        .2
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes(b.try_into().unwrap()))
        .collect();
    entry.1 = f(&entry.1, &mut values);
    entry.2 = values.iter().flat_map(|v| v.to_le_bytes()).collect();
    let views: Vec<(String, TensorView)> = data
        .iter()
        .map(|(n, (d, s, b))| (n.clone(), TensorView::new(*d, s.clone(), b).unwrap()))
        .collect();
    safetensors::serialize(views, header.metadata()).unwrap()
}

#[test]
fn quantize_is_deterministic_and_its_output_runs_int8() {
    let frames = pair("small");
    let options = QuantizeOptions {
        iters: 2,
        pad_mode: Default::default(),
        threads: 2,
        max_isa: None,
        clip: 1e-4,
        description: "small".into(),
        target: (0.3, 3.0),
        float_features: false,
    };
    let model_bytes = csflow::bundled_model_bytes().unwrap();
    let pairs = [(image(&frames.0), image(&frames.1))];
    let first = quantize(model_bytes, &pairs, &options).unwrap();
    let second = quantize(model_bytes, &pairs, &options).unwrap();
    assert!(first == second, "two calibrations gave different files");
    let model = Model::from_bytes(&first).unwrap();
    assert!(model.info().precisions.contains(&Precision::Int8));
    assert_eq!(model.info().metadata["int8_calibration"], "small");
    let (q, f) = (
        flow(&model, Precision::Int8, &frames),
        flow(&model, Precision::F32, &frames),
    );
    let e = mean_epe(&q, &f);
    assert!(e < 1.0, "int8 from a 1-pair calibration: mean EPE {e}");
}

#[test]
fn a_doubled_scale_is_caught_by_the_int8_tolerance() {
    let frames = pair("small");
    let bundled = Model::bundled().unwrap();
    let reference = flow(&bundled, Precision::F32, &frames);
    let baseline = mean_epe(&flow(&bundled, Precision::Int8, &frames), &reference);
    assert!(
        baseline <= INT8_MEAN_EPE,
        "bundled int8: mean EPE {baseline}"
    );
    // Weight scales of both encoders and the update block, and activation scales that a convolution
    // has folded into its weights. (An activation scale read only by element-wise ops cancels, since the
    // producer and the reader use the same value; the feature encoder normalises each convolution's
    // output per image, so a doubled weight scale inside it mostly cancels as it would in f32.)
    for name in [
        "int8.fnet.conv1.scale",
        "int8.fnet.conv2.scale",
        "int8.cnet.conv2.scale",
        "int8.update_block.encoder.convc1.scale",
        "int8.update_block.gru.convq1.scale",
        "int8.update_block.flow_head.conv2.scale",
        "int8.point.update_block.encoder.convc1",
        "int8.point.corr.0.all_pairs",
    ] {
        // A point is [scale, zero]: only its scale doubles.
        let scales = if name.starts_with("int8.point.") {
            1
        } else {
            usize::MAX
        };
        let bytes = edited(name, |v| v.iter_mut().take(scales).for_each(|s| *s *= 2.0));
        let model = Model::from_bytes(&bytes).unwrap();
        let q = flow(&model, Precision::Int8, &frames);
        let (mean, p99) = (mean_epe(&q, &reference), p99_epe(&q, &reference));
        eprintln!(
            "{name} x2: EPE(int8, f32) mean {mean:.3} p99 {p99:.3} px (bundled mean {baseline:.3})"
        );
        assert!(
            mean > INT8_MEAN_EPE || p99 > INT8_P99_EPE,
            "{name} doubled went unnoticed: EPE mean {mean}, p99 {p99}"
        );
    }
}

#[test]
fn a_damaged_int8_section_is_rejected_by_name() {
    let negative = edited("int8.update_block.mask.2.scale", |v| v[3] = -v[3]);
    let err = Model::from_bytes(&negative)
        .err()
        .expect("negative scale accepted");
    assert!(
        err.to_string().contains("int8.update_block.mask.2.scale"),
        "{err}"
    );
    let bad_zero = edited("int8.point.cnet.inp", |v| v[1] = 300.0);
    let err = Model::from_bytes(&bad_zero)
        .err()
        .expect("zero point 300 accepted");
    assert!(err.to_string().contains("int8.point.cnet.inp"), "{err}");
    let nan = edited("int8.fnet.conv1.scale", |v| v[0] = f32::NAN);
    let err = Model::from_bytes(&nan).err().expect("NaN scale accepted");
    assert!(err.to_string().contains("int8.fnet.conv1.scale"), "{err}");
}

/// Files from before `convf1`'s output was calibrated per channel hold one quantization for it; it is
/// then every channel's, and gives the flow of a file repeating it for each channel.
#[test]
fn a_point_stored_once_is_shared_by_its_channels() {
    let name = "int8.point.update_block.encoder.convf1";
    let shared = reshaped(name, |shape, v| {
        assert_eq!(shape, [128, 2], "{name} is not per channel");
        v.truncate(2);
        vec![2]
    });
    let repeated = reshaped(name, |shape, v| {
        *v = v[..2].repeat(128);
        shape.to_vec()
    });
    let frames = pair("small");
    let int8 = |bytes: &[u8]| flow(&Model::from_bytes(bytes).unwrap(), Precision::Int8, &frames);
    let shared_flow = int8(&shared);
    assert!(
        shared_flow == int8(&repeated),
        "a shared point differs from the same one repeated"
    );
    assert!(
        shared_flow != flow(&Model::bundled().unwrap(), Precision::Int8, &frames),
        "the per-channel point made no difference"
    );
}

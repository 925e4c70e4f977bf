//! Model files: every malformed input is an error that names the problem, never a panic.

mod common;
use common::repo;
use csflow::{Error, Model};
use safetensors::tensor::{Dtype, TensorView};
use safetensors::SafeTensors;
use std::collections::HashMap;

fn bundled_bytes() -> Vec<u8> {
    std::fs::read(repo("models/csflow-default.safetensors")).unwrap()
}

/// Re-serialises the bundled model after `edit` changed its tensors (name → (dtype, shape, bytes)) or
/// metadata.
fn rewrite(
    edit: impl FnOnce(&mut Vec<(String, Dtype, Vec<usize>, Vec<u8>)>, &mut HashMap<String, String>),
) -> Vec<u8> {
    let bytes = bundled_bytes();
    let (_, header) = SafeTensors::read_metadata(&bytes).unwrap();
    let mut meta = header.metadata().clone().unwrap_or_default();
    let file = SafeTensors::deserialize(&bytes).unwrap();
    let mut tensors: Vec<_> = file
        .tensors()
        .into_iter()
        .map(|(n, t)| (n, t.dtype(), t.shape().to_vec(), t.data().to_vec()))
        .collect();
    edit(&mut tensors, &mut meta);
    let views: Vec<(String, TensorView)> = tensors
        .iter()
        .map(|(n, d, s, b)| (n.clone(), TensorView::new(*d, s.clone(), b).unwrap()))
        .collect();
    safetensors::serialize(views, &Some(meta)).unwrap()
}

fn format_error(bytes: &[u8]) -> String {
    match Model::from_bytes(bytes) {
        Err(Error::ModelFormat(m)) => m,
        Err(other) => panic!("expected a model-format error, got {other}"),
        Ok(_) => panic!("a bad model file loaded"),
    }
}

#[test]
fn bundled_model_loads_with_its_metadata() {
    let model = Model::bundled().unwrap();
    assert_eq!(model.info().architecture, "csflow");
    assert_eq!(model.info().format_version, 1);
    assert_eq!(model.info().default_iters, 12);
}

#[test]
fn truncated_and_garbage_files_are_errors() {
    let bytes = bundled_bytes();
    for len in [0, 7, 8, 100, bytes.len() / 2, bytes.len() - 1] {
        let message = format_error(&bytes[..len]);
        assert!(
            message.contains("safetensors"),
            "truncated to {len}: {message}"
        );
    }
    let mut flipped = bytes.clone();
    flipped[20] = b'!';
    format_error(&flipped);
    format_error(&[0xff; 64]);
}

#[test]
fn missing_tensor_is_named() {
    let bytes = rewrite(|t, _| t.retain(|(n, ..)| n != "update_block.gru.convq2.bias"));
    assert_eq!(
        format_error(&bytes),
        "missing tensor `update_block.gru.convq2.bias`"
    );
}

#[test]
fn wrong_shape_is_named() {
    let bytes = rewrite(|t, _| {
        let entry = t.iter_mut().find(|(n, ..)| n == "cnet.conv2.bias").unwrap();
        entry.2 = vec![128];
        entry.3.truncate(128 * 2);
    });
    assert_eq!(
        format_error(&bytes),
        "tensor `cnet.conv2.bias` has shape [128], expected [256]"
    );
}

#[test]
fn unexpected_and_prefixed_keys_are_named() {
    let bytes = rewrite(|t, _| {
        let entry = t.iter_mut().find(|(n, ..)| n == "fnet.conv1.bias").unwrap();
        entry.0 = "module._model.fnet.conv1.bias".into();
    });
    assert_eq!(format_error(&bytes), "missing tensor `fnet.conv1.bias`");
    let bytes = rewrite(|t, _| t.push(("extra.weight".into(), Dtype::F32, vec![1], vec![0; 4])));
    assert!(format_error(&bytes).starts_with("unexpected tensor `extra.weight`"));
}

#[test]
fn wrong_dtype_and_non_finite_values_are_named() {
    let bytes = rewrite(|t, _| {
        let entry = t.iter_mut().find(|(n, ..)| n == "fnet.conv2.bias").unwrap();
        entry.1 = Dtype::I16;
    });
    assert_eq!(
        format_error(&bytes),
        "tensor `fnet.conv2.bias` has dtype I16, expected F32 or F16"
    );
    let bytes = rewrite(|t, _| {
        let entry = t
            .iter_mut()
            .find(|(n, ..)| n == "update_block.mask.2.weight")
            .unwrap();
        entry.3[6..8].copy_from_slice(&half::f16::NAN.to_le_bytes());
    });
    assert_eq!(
        format_error(&bytes),
        "tensor `update_block.mask.2.weight` holds a non-finite value at index 3"
    );
}

#[test]
fn metadata_is_checked() {
    let bytes = rewrite(|_, m| {
        m.remove("format_version");
    });
    assert!(format_error(&bytes).contains("format_version"));
    let bytes = rewrite(|_, m| {
        m.insert("format_version".into(), "2".into());
    });
    assert!(format_error(&bytes).contains("not supported"));
    let bytes = rewrite(|_, m| {
        m.insert("architecture".into(), "raft".into());
    });
    assert!(format_error(&bytes).contains("raft"));
}

#[test]
fn f32_and_f16_files_of_the_same_weights_load_alike() {
    // Widening the bundled f16 tensors to f32 must not change a single flow value.
    let bytes = rewrite(|t, _| {
        for (_, dtype, _, data) in t.iter_mut().filter(|(_, d, ..)| *d == Dtype::F16) {
            *dtype = Dtype::F32;
            *data = data
                .chunks_exact(2)
                .flat_map(|b| {
                    half::f16::from_le_bytes([b[0], b[1]])
                        .to_f32()
                        .to_le_bytes()
                })
                .collect();
        }
    });
    let fx = common::Fixture::load("bundled-kitti-1");
    let mut a = csflow::Session::new(&Model::from_bytes(&bytes).unwrap(), fx.options()).unwrap();
    let mut b = csflow::Session::new(&Model::bundled().unwrap(), fx.options()).unwrap();
    assert_eq!(common::run(&mut a, &fx).flow, common::run(&mut b, &fx).flow);
}

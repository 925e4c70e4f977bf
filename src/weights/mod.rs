//! The model file: safetensors with the official CSFlow state_dict keys (bare, no `module.` prefix) and a
//! `__metadata__` naming the format version and architecture. Loading validates every name, shape and
//! dtype against the architecture and reports the first wrong tensor by name.

pub mod int8;

use crate::error::{format_error, Result};
use int8::Int8Section;
use safetensors::{Dtype, SafeTensors};
use std::collections::{BTreeMap, HashMap};
use std::ops::Range;

pub const FORMAT_VERSION: u32 = 1;
pub const ARCHITECTURE: &str = "csflow";

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Kind {
    /// Weights and BatchNorm statistics: f32 or f16 in the file, f32 in memory.
    Float,
    /// `num_batches_tracked`: an int64 scalar, validated and ignored.
    Count,
}

#[derive(Clone, Debug)]
struct Spec {
    name: String,
    shape: Vec<usize>,
    kind: Kind,
}

fn conv_spec(specs: &mut Vec<Spec>, name: &str, shape: [usize; 4], bias: bool) {
    specs.push(Spec {
        name: format!("{name}.weight"),
        shape: shape.to_vec(),
        kind: Kind::Float,
    });
    if bias {
        specs.push(Spec {
            name: format!("{name}.bias"),
            shape: vec![shape[0]],
            kind: Kind::Float,
        });
    }
}

fn batch_norm_spec(specs: &mut Vec<Spec>, name: &str, channels: usize) {
    for field in ["weight", "bias", "running_mean", "running_var"] {
        specs.push(Spec {
            name: format!("{name}.{field}"),
            shape: vec![channels],
            kind: Kind::Float,
        });
    }
    specs.push(Spec {
        name: format!("{name}.num_batches_tracked"),
        shape: vec![],
        kind: Kind::Count,
    });
}

/// The 203 tensors of the official state_dict, derived from the architecture.
fn architecture() -> Vec<Spec> {
    let mut specs = Vec::with_capacity(TENSOR_COUNT);
    let s = &mut specs;
    for (net, batch) in [("fnet", false), ("cnet", true)] {
        if batch {
            batch_norm_spec(s, &format!("{net}.norm1"), 64);
        }
        conv_spec(s, &format!("{net}.conv1"), [64, 3, 7, 7], true);
        for (layer, index, cin, cout, stride) in ENCODER_BLOCKS {
            let block = format!("{net}.layer{layer}.{index}");
            conv_spec(s, &format!("{block}.conv1"), [cout, cin, 3, 3], true);
            conv_spec(s, &format!("{block}.conv2"), [cout, cout, 3, 3], true);
            if batch {
                batch_norm_spec(s, &format!("{block}.norm1"), cout);
                batch_norm_spec(s, &format!("{block}.norm2"), cout);
                if stride == 2 {
                    batch_norm_spec(s, &format!("{block}.norm3"), cout);
                }
            }
            if stride == 2 {
                conv_spec(s, &format!("{block}.downsample.0"), [cout, cin, 1, 1], true);
                if batch {
                    batch_norm_spec(s, &format!("{block}.downsample.1"), cout);
                }
            }
        }
        conv_spec(s, &format!("{net}.conv2"), [256, 128, 1, 1], true);
    }
    for branch in ["conv1_1", "conv1_2", "conv2_1", "conv2_2"] {
        conv_spec(
            s,
            &format!("strip_corr_block_v2.{branch}.conv"),
            [256, 256, 1, 1],
            false,
        );
        batch_norm_spec(s, &format!("strip_corr_block_v2.{branch}.bn"), 256);
    }
    for (name, shape) in UPDATE_BLOCK_CONVS {
        conv_spec(s, &format!("update_block.{name}"), shape, true);
    }
    specs
}

const UPDATE_BLOCK_CONVS: [(&str, [usize; 4]); 15] = [
    ("encoder.convc1", [256, 648, 1, 1]),
    ("encoder.convc2", [192, 256, 3, 3]),
    ("encoder.convf1", [128, 2, 7, 7]),
    ("encoder.convf2", [64, 128, 3, 3]),
    ("encoder.conv", [126, 256, 3, 3]),
    ("gru.convz1", [128, 384, 1, 5]),
    ("gru.convr1", [128, 384, 1, 5]),
    ("gru.convq1", [128, 384, 1, 5]),
    ("gru.convz2", [128, 384, 5, 1]),
    ("gru.convr2", [128, 384, 5, 1]),
    ("gru.convq2", [128, 384, 5, 1]),
    ("flow_head.conv1", [256, 128, 3, 3]),
    ("flow_head.conv2", [2, 256, 3, 3]),
    ("mask.0", [256, 128, 3, 3]),
    ("mask.2", [576, 256, 1, 1]),
];

/// `(layer, index, in channels, out channels, stride)` of the six residual blocks of both encoders.
pub(crate) const ENCODER_BLOCKS: [(usize, usize, usize, usize, usize); 6] = [
    (1, 0, 64, 64, 1),
    (1, 1, 64, 64, 1),
    (2, 0, 64, 96, 2),
    (2, 1, 96, 96, 1),
    (3, 0, 96, 128, 2),
    (3, 1, 128, 128, 1),
];

/// Number of tensors a model file holds.
pub const TENSOR_COUNT: usize = 203;

/// The validated contents of a model file, f32 in memory.
pub struct WeightFile {
    pub metadata: BTreeMap<String, String>,
    /// Every float tensor's values, back to back in one allocation: dropped at once when the model is
    /// built (many separate buffers would stay in the allocator's heap after loading).
    values: Vec<f32>,
    tensors: HashMap<String, Range<usize>>,
    /// The int8 quantization written by `csflow quantize`, when the file has one.
    pub int8: Option<Int8Section>,
}

impl WeightFile {
    pub fn parse(bytes: &[u8]) -> Result<WeightFile> {
        crate::framing::check(bytes)?;
        let (_, header) = SafeTensors::read_metadata(bytes)
            .map_err(|e| format_error(format!("not a safetensors file: {e}")))?;
        let metadata: BTreeMap<String, String> = header
            .metadata()
            .clone()
            .unwrap_or_default()
            .into_iter()
            .collect();
        check_metadata(&metadata)?;
        let file = SafeTensors::deserialize(bytes)
            .map_err(|e| format_error(format!("corrupt safetensors data: {e}")))?;
        let specs = architecture();
        debug_assert_eq!(specs.len(), TENSOR_COUNT);
        let floats = specs
            .iter()
            .filter(|spec| spec.kind == Kind::Float)
            .map(|spec| spec.shape.iter().product::<usize>())
            .sum();
        let mut all = Vec::with_capacity(floats);
        let mut tensors = HashMap::with_capacity(specs.len());
        for spec in &specs {
            let view = file
                .tensor(&spec.name)
                .map_err(|_| format_error(format!("missing tensor `{}`", spec.name)))?;
            if view.shape() != spec.shape.as_slice() {
                return Err(format_error(format!(
                    "tensor `{}` has shape {:?}, expected {:?}",
                    spec.name,
                    view.shape(),
                    spec.shape
                )));
            }
            match (spec.kind, view.dtype()) {
                (Kind::Count, Dtype::I64) => {}
                (Kind::Float, Dtype::F32 | Dtype::F16) => {
                    let start = all.len();
                    append_f32(view.dtype(), view.data(), &mut all);
                    let values = &all[start..];
                    if let Some(bad) = values.iter().position(|v| !v.is_finite()) {
                        return Err(format_error(format!(
                            "tensor `{}` holds a non-finite value at index {bad}",
                            spec.name
                        )));
                    }
                    // A negative variance folds into NaN weights, which a following ReLU would hide.
                    if spec.name.ends_with(".running_var") {
                        if let Some(bad) = values.iter().position(|v| *v < 0.0) {
                            return Err(format_error(format!(
                                "tensor `{}` holds a negative variance {} at index {bad}",
                                spec.name, values[bad]
                            )));
                        }
                    }
                    tensors.insert(spec.name.clone(), start..all.len());
                }
                (kind, dtype) => {
                    let want = if kind == Kind::Count {
                        "I64"
                    } else {
                        "F32 or F16"
                    };
                    return Err(format_error(format!(
                        "tensor `{}` has dtype {dtype:?}, expected {want}",
                        spec.name
                    )));
                }
            }
        }
        let mut extra: Vec<&str> = file
            .names()
            .into_iter()
            .map(String::as_str)
            .filter(|n| !n.starts_with(int8::PREFIX) && !specs.iter().any(|s| s.name == *n))
            .collect();
        extra.sort_unstable();
        if let Some(name) = extra.first() {
            return Err(format_error(format!("unexpected tensor `{name}` (a prefixed official checkpoint? convert it with tools/convert.py)")));
        }
        let int8 = Int8Section::parse(&file)?;
        Ok(WeightFile {
            metadata,
            values: all,
            tensors,
            int8,
        })
    }

    /// The f32 values of a tensor the architecture has; a misspelt name is a bug, not bad input.
    pub fn get(&self, name: &str) -> &[f32] {
        let range = self
            .tensors
            .get(name)
            .unwrap_or_else(|| panic!("tensor `{name}` is not part of the architecture"));
        &self.values[range.clone()]
    }
}

fn check_metadata(metadata: &BTreeMap<String, String>) -> Result<()> {
    let version = metadata.get("format_version").ok_or_else(|| {
        format_error("__metadata__ has no `format_version`: not a csflow model file (convert checkpoints with tools/convert.py)")
    })?;
    if version.trim().parse::<u32>().ok() != Some(FORMAT_VERSION) {
        return Err(format_error(format!(
            "format_version {version:?} is not supported (this library reads {FORMAT_VERSION})"
        )));
    }
    match metadata.get("architecture") {
        Some(a) if a == ARCHITECTURE => Ok(()),
        Some(a) => Err(format_error(format!(
            "architecture {a:?} is not {ARCHITECTURE:?}"
        ))),
        None => Err(format_error("__metadata__ has no `architecture`")),
    }
}

/// Appends the little-endian `F16` or `F32` values of `data` to `out`, as f32.
fn append_f32(dtype: Dtype, data: &[u8], out: &mut Vec<f32>) {
    match dtype {
        Dtype::F16 => out.extend(
            data.chunks_exact(2)
                .map(|b| half::f16::from_le_bytes([b[0], b[1]]).to_f32()),
        ),
        _ => out.extend(
            data.chunks_exact(4)
                .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])),
        ),
    }
}

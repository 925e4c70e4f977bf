//! The `int8.` section of a model file: each quantization point's scale and zero point, the quantized
//! convolutions, and the layers the int8 network keeps in float. Parsing and writing only; what the
//! numbers mean and how they are calibrated is `model::quant`.

use crate::error::{format_error, Result};
use crate::kernels::Quant;
use safetensors::{Dtype, SafeTensors};
use std::collections::{BTreeMap, BTreeSet};

/// Tensor names of the int8 section start with this.
pub const PREFIX: &str = "int8.";

/// The scales a calibrated network can have (a code step of an activation, or a weight unit with the
/// input scale folded in); a scale outside is taken for damage, named, and the file rejected.
pub const SCALE_RANGE: std::ops::RangeInclusive<f32> = 1e-12..=1e7;

/// The largest int32 bias magnitude a file may hold: with the zero-point corrections and products a
/// convolution adds (below 2^28 for the largest layer), sums then stay inside i32.
pub const BIAS_LIMIT: i32 = 1 << 30;

fn plausible(scale: f32) -> bool {
    SCALE_RANGE.contains(&scale)
}

/// A quantized convolution as stored: codes `[cout, cin, kh, kw]`; per output channel the real value of
/// one unit of `code × input code` (input scales are folded in); the bias in those units.
#[derive(Clone, Debug, PartialEq)]
pub struct QuantizedConv {
    pub shape: [usize; 4],
    pub codes: Vec<i8>,
    pub scale: Vec<f32>,
    pub bias: Vec<i32>,
}

/// What an int8 model adds to the float weights.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Int8Section {
    /// One quantization per point, or one per channel (pre-normalisation convolution outputs).
    pub points: BTreeMap<String, Vec<Quant>>,
    pub convs: BTreeMap<String, QuantizedConv>,
    /// Layers the int8 network computes in f32 (chosen by `csflow quantize`'s sensitivity search),
    /// stored as `int8.float.LAYER` (F32 `[1]`, the precision's bits: 32).
    pub float: BTreeSet<String>,
}

impl Int8Section {
    /// The section of a model file, or `None` when it has no int8 tensors.
    pub fn parse(file: &SafeTensors) -> Result<Option<Int8Section>> {
        let mut section = Int8Section::default();
        let mut names: Vec<&String> = file.names();
        names.sort_unstable();
        for name in names.into_iter().filter(|n| n.starts_with(PREFIX)) {
            let key = &name[PREFIX.len()..];
            let view = file
                .tensor(name)
                .map_err(|e| format_error(format!("tensor `{name}`: {e}")))?;
            let bad = |what: &str| format_error(format!("int8 tensor `{name}` {what}"));
            if let Some(point) = key.strip_prefix("point.") {
                let shape = view.shape();
                if view.dtype() != Dtype::F32 || shape.last() != Some(&2) || shape.len() > 2 {
                    return Err(bad("must be F32 [scale, zero] or [channels, 2]"));
                }
                let mut quants = Vec::new();
                for v in f32s(view.data()).chunks_exact(2) {
                    let zero = v[1] as i32;
                    if !plausible(v[0]) || v[1] != zero as f32 || !(0..=255).contains(&zero) {
                        return Err(bad(&format!(
                            "has a scale outside {SCALE_RANGE:?} ({}) or a zero point outside 0..=255 ({})",
                            v[0], v[1]
                        )));
                    }
                    quants.push(Quant { scale: v[0], zero });
                }
                section.points.insert(point.to_string(), quants);
            } else if let Some(layer) = key.strip_prefix("float.") {
                if view.dtype() != Dtype::F32 || view.shape() != [1] || f32s(view.data()) != [32.0]
                {
                    return Err(bad("must be F32 [1] holding 32"));
                }
                section.float.insert(layer.to_string());
            } else if let Some(conv) = key.strip_suffix(".codes") {
                if view.dtype() != Dtype::I8 || view.shape().len() != 4 {
                    return Err(bad("must be I8 with 4 dimensions"));
                }
                let s = view.shape();
                let entry = section.convs.entry(conv.to_string()).or_insert_with(empty);
                entry.shape = [s[0], s[1], s[2], s[3]];
                entry.codes = view.data().iter().map(|&b| b as i8).collect();
            } else if let Some(conv) = key.strip_suffix(".scale") {
                if view.dtype() != Dtype::F32 || view.shape().len() != 1 {
                    return Err(bad("must be F32 with 1 dimension"));
                }
                let v = f32s(view.data());
                if let Some(s) = v.iter().find(|s| !plausible(**s)) {
                    return Err(bad(&format!("holds a scale {s} outside {SCALE_RANGE:?}")));
                }
                section
                    .convs
                    .entry(conv.to_string())
                    .or_insert_with(empty)
                    .scale = v;
            } else if let Some(conv) = key.strip_suffix(".bias") {
                if view.dtype() != Dtype::I32 || view.shape().len() != 1 {
                    return Err(bad("must be I32 with 1 dimension"));
                }
                let bias: Vec<i32> = view
                    .data()
                    .chunks_exact(4)
                    .map(|b| i32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                    .collect();
                if let Some(b) = bias.iter().find(|b| b.unsigned_abs() > BIAS_LIMIT as u32) {
                    return Err(bad(&format!("holds a bias {b} beyond ±{BIAS_LIMIT}")));
                }
                section
                    .convs
                    .entry(conv.to_string())
                    .or_insert_with(empty)
                    .bias = bias;
            } else {
                return Err(bad("is not a point, codes, scale or bias"));
            }
        }
        for (name, c) in &section.convs {
            let cout = c.shape[0];
            if c.codes.is_empty() || c.scale.len() != cout || c.bias.len() != cout {
                return Err(format_error(format!(
                    "int8 convolution `{name}` lacks codes, or its scale or bias does not have {cout} values"
                )));
            }
        }
        let empty =
            section.points.is_empty() && section.convs.is_empty() && section.float.is_empty();
        Ok((!empty).then_some(section))
    }

    /// Fails on an entry of this section that building the network (which made `used`) did not read:
    /// an int8 tensor for a layer or point the network does not have.
    pub fn check_all_used(&self, used: &Int8Section) -> Result<()> {
        let unused_point = self.points.keys().find(|k| !used.points.contains_key(*k));
        if let Some(name) = unused_point {
            return Err(format_error(format!(
                "int8 tensor `{PREFIX}point.{name}` is not a quantization point of the network"
            )));
        }
        if let Some(name) = self.float.iter().find(|k| !used.float.contains(*k)) {
            return Err(format_error(format!(
                "int8 tensor `{PREFIX}float.{name}` names a layer the int8 network cannot compute in float"
            )));
        }
        match self.convs.keys().find(|k| !used.convs.contains_key(*k)) {
            Some(name) => Err(format_error(format!(
                "int8 convolution `{name}` is not a layer of the network"
            ))),
            None => Ok(()),
        }
    }

    /// The section as safetensors entries (name, dtype, shape, little-endian bytes), in name order.
    pub fn tensors(&self) -> Vec<(String, Dtype, Vec<usize>, Vec<u8>)> {
        let mut out = Vec::new();
        for (name, quants) in &self.points {
            let bytes = quants
                .iter()
                .flat_map(|q| [q.scale, q.zero as f32])
                .flat_map(|v| v.to_le_bytes())
                .collect();
            let shape = match quants.len() {
                1 => vec![2],
                c => vec![c, 2],
            };
            out.push((format!("{PREFIX}point.{name}"), Dtype::F32, shape, bytes));
        }
        for name in &self.float {
            let bytes = 32f32.to_le_bytes().to_vec();
            out.push((format!("{PREFIX}float.{name}"), Dtype::F32, vec![1], bytes));
        }
        for (name, c) in &self.convs {
            let codes = c.codes.iter().map(|&v| v as u8).collect();
            out.push((
                format!("{PREFIX}{name}.codes"),
                Dtype::I8,
                c.shape.to_vec(),
                codes,
            ));
            let scale = c.scale.iter().flat_map(|v| v.to_le_bytes()).collect();
            out.push((
                format!("{PREFIX}{name}.scale"),
                Dtype::F32,
                vec![c.shape[0]],
                scale,
            ));
            let bias = c.bias.iter().flat_map(|v| v.to_le_bytes()).collect();
            out.push((
                format!("{PREFIX}{name}.bias"),
                Dtype::I32,
                vec![c.shape[0]],
                bias,
            ));
        }
        out.sort_by(|a, b| a.0.cmp(&b.0));
        out
    }
}

fn empty() -> QuantizedConv {
    QuantizedConv {
        shape: [0; 4],
        codes: Vec::new(),
        scale: Vec::new(),
        bias: Vec::new(),
    }
}

fn f32s(data: &[u8]) -> Vec<f32> {
    data.chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect()
}

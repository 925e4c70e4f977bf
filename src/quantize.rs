//! `csflow quantize`: calibrate the int8 profile on frame pairs and write a model file holding the float
//! weights unchanged plus the int8 section. Deterministic: the same model, pairs and options give the same
//! bytes (the file is written with sorted keys; calibration records exact minima and maxima).

use crate::error::{invalid, Result};
use crate::model::build::{Builder, QuantSource};
use crate::model::csflow::Net;
use crate::model::quant::{Calibrator, Int8Section, Recorder, PREFIX};
use crate::weights::WeightFile;
use crate::{FlowOutput, Image, Isa, Model, PadMode, Session, SessionOptions};
use safetensors::{Dtype, SafeTensors};
use std::collections::BTreeMap;

/// How calibration runs.
#[derive(Clone, Debug)]
pub struct QuantizeOptions {
    /// Refinement iterations per calibration pair (0: the model's default).
    pub iters: usize,
    pub pad_mode: PadMode,
    pub threads: usize,
    pub max_isa: Option<Isa>,
    /// Fraction of each point's values allowed outside its range at each end (outliers that would
    /// otherwise stretch the scale); 0 takes the minimum and maximum.
    pub clip: f64,
    /// Recorded in the file's metadata (`int8_calibration`), e.g. the calibration file names.
    pub description: String,
}

/// Calibrates `model_bytes` (a csflow model file) on `pairs` and returns the quantized model file.
pub fn quantize(
    model_bytes: &[u8],
    pairs: &[(Image, Image)],
    options: &QuantizeOptions,
) -> Result<Vec<u8>> {
    if pairs.is_empty() {
        return Err(invalid("quantize needs at least one calibration pair"));
    }
    // A stale int8 section (from an older calibration) is replaced, so only the float part is loaded.
    let mut float_weights = WeightFile::parse(model_bytes)?;
    float_weights.int8 = None;
    let model = Model::from_weights(float_weights)?;
    let max_width = pairs.iter().map(|p| p.0.width).max().unwrap_or(0);
    let max_height = pairs.iter().map(|p| p.0.height).max().unwrap_or(0);
    let mut session = Session::new(
        &model,
        SessionOptions {
            max_width,
            max_height,
            iters: options.iters,
            threads: options.threads,
            pad_mode: options.pad_mode,
            max_isa: options.max_isa,
            ..Default::default()
        },
    )?;
    let calibrator = Calibrator::default();
    for (a, b) in pairs {
        let mut flow = vec![0f32; a.width * a.height * 2];
        let mut out = FlowOutput::dense(&mut flow, a.width);
        session.run_observed(a, b, &mut out, Some(&calibrator))?;
    }
    let weights = WeightFile::parse(model_bytes)?;
    let ranges = calibrator.ranges(options.clip);
    let builder = Builder::new(&weights, QuantSource::Quantize(&ranges));
    let _: Net<u8> = Net::load(&builder);
    let section = builder.finish()?;
    let mut metadata = weights.metadata.clone();
    metadata.insert("int8_calibration".into(), options.description.clone());
    metadata.insert(
        "int8_method".into(),
        format!(
            "per-tensor asymmetric uint8 activations over {} pairs at {} iterations, clipping {} of the values at each end; \
             symmetric per-output-channel int8 weights; int32 bias; requantization by 31-bit multiplier and shift",
            pairs.len(),
            options.clip,
            session.iters()
        ),
    );
    write_model(model_bytes, &section, &metadata)
}

/// The float tensors of `model_bytes` (dtypes unchanged, any old int8 section dropped) and `section`.
fn write_model(
    model_bytes: &[u8],
    section: &Int8Section,
    metadata: &BTreeMap<String, String>,
) -> Result<Vec<u8>> {
    let file = SafeTensors::deserialize(model_bytes)
        .map_err(|e| invalid(format!("corrupt model file: {e}")))?;
    let mut tensors: Vec<(String, Dtype, Vec<usize>, Vec<u8>)> = file
        .tensors()
        .into_iter()
        .filter(|(name, _)| !name.starts_with(PREFIX))
        .map(|(name, v)| (name, v.dtype(), v.shape().to_vec(), v.data().to_vec()))
        .collect();
    tensors.extend(section.tensors());
    tensors.sort_by(|a, b| a.0.cmp(&b.0));
    Ok(serialize(&tensors, metadata))
}

/// A safetensors file with keys in sorted order (the crate's writer orders metadata by hash).
fn serialize(
    tensors: &[(String, Dtype, Vec<usize>, Vec<u8>)],
    metadata: &BTreeMap<String, String>,
) -> Vec<u8> {
    let mut header = String::from("{\"__metadata__\":{");
    let entries: Vec<String> = metadata
        .iter()
        .map(|(k, v)| format!("{}:{}", json_string(k), json_string(v)))
        .collect();
    header += &entries.join(",");
    header += "}";
    let mut offset = 0;
    for (name, dtype, shape, data) in tensors {
        let dims: Vec<String> = shape.iter().map(|d| d.to_string()).collect();
        header += &format!(
            ",{}:{{\"dtype\":\"{dtype:?}\",\"shape\":[{}],\"data_offsets\":[{offset},{}]}}",
            json_string(name),
            dims.join(","),
            offset + data.len()
        );
        offset += data.len();
    }
    header += "}";
    while header.len() % 8 != 0 {
        header.push(' ');
    }
    let mut out = Vec::with_capacity(8 + header.len() + offset);
    out.extend_from_slice(&(header.len() as u64).to_le_bytes());
    out.extend_from_slice(header.as_bytes());
    for (_, _, _, data) in tensors {
        out.extend_from_slice(data);
    }
    out
}

fn json_string(s: &str) -> String {
    let mut out = String::from("\"");
    for c in s.chars() {
        match c {
            '"' => out += "\\\"",
            '\\' => out += "\\\\",
            c if (c as u32) < 0x20 => out += &format!("\\u{:04x}", c as u32),
            c => out.push(c),
        }
    }
    out.push('"');
    out
}

/// Quantization error at one point: relative RMS `‖q − f‖ / ‖f‖` of the profile's tensor `q` against
/// the f32 tensor `f`, at its first and last occurrence in the frame (the update block's points occur
/// once per iteration).
#[derive(Clone, Debug)]
pub struct PointError {
    pub name: String,
    pub occurrences: usize,
    pub first: f64,
    pub last: f64,
}

/// Runs `precision` and f32 on one pair with the same options and compares every quantization point.
pub fn quantization_report(
    model: &Model,
    frame1: &Image,
    frame2: &Image,
    options: SessionOptions,
) -> Result<Vec<PointError>> {
    let record = |precision| -> Result<Vec<(String, Vec<f32>)>> {
        let mut session = Session::new(
            model,
            SessionOptions {
                precision,
                ..options
            },
        )?;
        let recorder = Recorder::default();
        let mut flow = vec![0f32; frame1.width * frame1.height * 2];
        let mut out = FlowOutput::dense(&mut flow, frame1.width);
        session.run_observed(frame1, frame2, &mut out, Some(&recorder))?;
        let mut tensors = recorder
            .tensors
            .into_inner()
            .unwrap_or_else(|e| e.into_inner());
        tensors.push(("flow".into(), flow));
        Ok(tensors)
    };
    let reference = record(crate::Precision::F32)?;
    let quantized = record(options.precision)?;
    let mut report: Vec<PointError> = Vec::new();
    for ((name, f), (_, q)) in reference.iter().zip(&quantized) {
        let err = relative_rms(f, q);
        match report.iter_mut().find(|p| &p.name == name) {
            Some(p) => {
                p.occurrences += 1;
                p.last = err;
            }
            None => report.push(PointError {
                name: name.clone(),
                occurrences: 1,
                first: err,
                last: err,
            }),
        }
    }
    Ok(report)
}

fn relative_rms(reference: &[f32], value: &[f32]) -> f64 {
    let (mut diff, mut norm) = (0f64, 0f64);
    for (&f, &q) in reference.iter().zip(value) {
        diff += (q as f64 - f as f64).powi(2);
        norm += (f as f64).powi(2);
    }
    (diff / norm.max(f64::MIN_POSITIVE)).sqrt()
}

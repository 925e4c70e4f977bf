//! `csflow quantize`: calibrate the int8 profile on frame pairs and write a model file holding the float
//! weights unchanged plus the int8 section. Deterministic: the same model, pairs and options give the same
//! bytes (the file is written with sorted keys; calibration records exact minima and maxima).

use crate::error::{invalid, Result};
use crate::kernels::Quant;
use crate::model::build::{Builder, QuantSource};
use crate::model::csflow::Net;
use crate::model::quant::{Calibrator, Int8Section, Observer, Recorder, Simulator, PREFIX};
use crate::weights::WeightFile;
use crate::{FlowOutput, Image, Isa, Model, PadMode, Session, SessionOptions};
use safetensors::{Dtype, SafeTensors};
use std::collections::{BTreeMap, BTreeSet};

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
    /// The flow error against f32 on the calibration pairs (mean over pairs of the mean EPE, and the
    /// largest 99th percentile, px) the sensitivity search keeps layers out of int8 to meet.
    pub target: (f64, f64),
    /// Whether the search may also keep the feature encoder in f32 (`FLOAT_FEATURES`). It lowers the
    /// int8 error most on real frames, but costs about a quarter more time and nearly triples the
    /// arena, and the int8 flow is then no longer bit-identical across ISA paths (the f32 encoder's
    /// rounding differs between them, and can move a feature to a neighbouring code).
    pub float_features: bool,
}

/// Layers the int8 runtime can compute in float with the same result on every ISA path (plain f32
/// loops), which the search may keep out of int8.
const FLOAT_CANDIDATES: [&str; 2] = [crate::model::update::CONVF1, crate::model::update::GRU_FLOW];

/// Calibrates `model_bytes` (a csflow model file) on `pairs` and returns the quantized model file.
pub fn quantize(
    model_bytes: &[u8],
    pairs: &[(Image, Image)],
    options: &QuantizeOptions,
) -> Result<Vec<u8>> {
    quantize_with_log(model_bytes, pairs, options).map(|(bytes, _)| bytes)
}

/// `quantize`, also returning the sensitivity search's steps with the int8 time per calibration pass
/// of each (kept out of the file, whose bytes must not depend on timing).
pub fn quantize_with_log(
    model_bytes: &[u8],
    pairs: &[(Image, Image)],
    options: &QuantizeOptions,
) -> Result<(Vec<u8>, Vec<String>)> {
    if pairs.is_empty() {
        return Err(invalid("quantize needs at least one calibration pair"));
    }
    // A stale int8 section (from an older calibration) is replaced, so only the float part is loaded.
    let mut float_weights = WeightFile::parse(model_bytes)?;
    float_weights.int8 = None;
    let model = Model::from_weights(float_weights)?;
    let max_width = pairs.iter().map(|p| p.0.width).max().unwrap_or(0);
    let max_height = pairs.iter().map(|p| p.0.height).max().unwrap_or(0);
    let mut session = Session::observing(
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
    let mut reference = Vec::new();
    for (a, b) in pairs {
        let mut flow = vec![0f32; a.width * a.height * 2];
        let mut out = FlowOutput::dense(&mut flow, a.width);
        session.run_observed(a, b, &mut out, Some(&calibrator))?;
        reference.push(flow);
    }
    let weights = WeightFile::parse(model_bytes)?;
    let ranges = calibrator.ranges(options.clip);
    let build =
        |float: &BTreeSet<String>, metadata: &BTreeMap<String, String>| -> Result<Vec<u8>> {
            let builder = Builder::new(&weights, QuantSource::Quantize(&ranges, float));
            let _: Net<u8> = Net::load(&builder);
            write_model(model_bytes, &builder.finish()?, metadata)
        };
    let evaluate = |float: &BTreeSet<String>| -> Result<(FlowError, f64)> {
        let model =
            Model::from_bytes_for(&build(float, &weights.metadata)?, &[crate::Precision::Int8])?;
        let mut session = Session::new(
            &model,
            SessionOptions {
                precision: crate::Precision::Int8,
                ..*session.options()
            },
        )?;
        let mut total = FlowError {
            mean: 0.0,
            p99: 0.0,
            max: 0.0,
        };
        let mut seconds = 0.0;
        for ((a, b), f) in pairs.iter().zip(&reference) {
            let mut flow = vec![0f32; a.width * a.height * 2];
            let start = std::time::Instant::now();
            session.run(a, b, &mut FlowOutput::dense(&mut flow, a.width))?;
            seconds += start.elapsed().as_secs_f64();
            let e = FlowError::between(f, &flow);
            total.mean += e.mean / pairs.len() as f64;
            total.p99 = total.p99.max(e.p99);
            total.max = total.max.max(e.max);
        }
        Ok((total, seconds))
    };
    let mut metadata = weights.metadata.clone();
    let mut candidates = FLOAT_CANDIDATES.to_vec();
    if options.float_features {
        candidates.insert(0, crate::model::csflow::FLOAT_FEATURES);
    }
    let (float, search, timed) = search_float_layers(evaluate, &candidates, options.target)?;
    metadata.insert("int8_calibration".into(), options.description.clone());
    metadata.insert("int8_float_layers".into(), search);
    metadata.insert(
        "int8_method".into(),
        format!(
            "asymmetric uint8 activations, per tensor or per channel (the feature encoder's convolutions before \
             their instance norms, the motion encoder's convf1), over {} pairs at {} iterations, clipping {} of the \
             values at each end; symmetric per-output-channel int8 weights; int32 bias; requantization by 31-bit \
             multiplier and shift; layers kept in f32 where int8_float_layers says",
            pairs.len(),
            session.iters(),
            options.clip
        ),
    );
    Ok((build(&float, &metadata)?, timed))
}

/// Greedy search: while the int8 flow error on the calibration pairs misses `target`, keeps out of int8
/// the candidate layer whose float computation lowers the mean error most, and stops when none lowers
/// it. Returns the layers kept and
/// a description of each step (for the file's metadata), and the steps with their int8 time.
fn search_float_layers(
    evaluate: impl Fn(&BTreeSet<String>) -> Result<(FlowError, f64)>,
    candidates: &[&str],
    target: (f64, f64),
) -> Result<(BTreeSet<String>, String, Vec<String>)> {
    let describe = |e: FlowError| format!("mean {:.4} px, p99 {:.4} px", e.mean, e.p99);
    let mut float = BTreeSet::new();
    let (mut error, seconds) = evaluate(&float)?;
    let mut log = vec![format!("all int8: {}", describe(error))];
    let mut timed = vec![format!("{}; int8 {seconds:.3} s", log[0])];
    let mut remaining: Vec<&str> = candidates.to_vec();
    while (error.mean > target.0 || error.p99 > target.1) && !remaining.is_empty() {
        let mut best: Option<(usize, FlowError, f64)> = None;
        for (i, layer) in remaining.iter().enumerate() {
            let mut trial = float.clone();
            trial.insert(layer.to_string());
            let (e, t) = evaluate(&trial)?;
            if best.is_none_or(|(_, b, _)| e.mean < b.mean) {
                best = Some((i, e, t));
            }
        }
        // A layer whose float computation does not lower the error would only cost time.
        let Some((i, e, t)) = best.filter(|(_, e, _)| e.mean < error.mean) else {
            break;
        };
        let layer = remaining.remove(i);
        float.insert(layer.to_string());
        log.push(format!("+ {layer} in f32: {}", describe(e)));
        timed.push(format!("{}; int8 {t:.3} s", log[log.len() - 1]));
        error = e;
    }
    log.push(format!(
        "target mean {} px, p99 {} px on the calibration pairs: {}",
        target.0,
        target.1,
        if error.mean <= target.0 && error.p99 <= target.1 {
            "met"
        } else {
            "not met"
        }
    ));
    timed.push(log[log.len() - 1].clone());
    Ok((float, log.join("; "), timed))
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

/// Endpoint error of a profile's full-resolution flow against the f32 flow of the same frames, px.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FlowError {
    pub mean: f64,
    pub p99: f64,
    pub max: f64,
}

impl FlowError {
    /// The endpoint errors of interleaved `(u, v)` flows `value` against `reference`.
    pub fn between(reference: &[f32], value: &[f32]) -> FlowError {
        let mut epe: Vec<f64> = reference
            .chunks_exact(2)
            .zip(value.chunks_exact(2))
            .map(|(f, q)| ((f[0] - q[0]) as f64).hypot((f[1] - q[1]) as f64))
            .collect();
        if epe.is_empty() {
            return FlowError {
                mean: 0.0,
                p99: 0.0,
                max: 0.0,
            };
        }
        epe.sort_by(f64::total_cmp);
        let p99 = epe[((epe.len() - 1) as f64 * 0.99).round() as usize];
        FlowError {
            mean: epe.iter().sum::<f64>() / epe.len() as f64,
            p99,
            max: epe[epe.len() - 1],
        }
    }
}

/// What `quantization_report` finds: every point's error and the flow's.
#[derive(Clone, Debug)]
pub struct QuantReport {
    pub points: Vec<PointError>,
    pub flow: FlowError,
}

/// Runs `precision` and f32 on one pair with the same options and compares every quantization point,
/// each occurrence with the same occurrence in the other run. Points of layers the profile computes in
/// float (an int8 feature encoder kept in f32 shows only its output) are not listed.
pub fn quantization_report(
    model: &Model,
    frame1: &Image,
    frame2: &Image,
    options: SessionOptions,
) -> Result<QuantReport> {
    let record = |precision| -> Result<Vec<(String, Vec<f32>)>> {
        let mut session = Session::observing(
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
    let mut occurrences: BTreeMap<&str, std::collections::VecDeque<&[f32]>> = BTreeMap::new();
    for (name, q) in &quantized {
        occurrences.entry(name).or_default().push_back(q);
    }
    let mut report: Vec<PointError> = Vec::new();
    for (name, f) in &reference {
        let Some(q) = occurrences
            .get_mut(name.as_str())
            .and_then(|o| o.pop_front())
        else {
            continue;
        };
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
    let flow = |t: &[(String, Vec<f32>)]| t.last().map(|(_, f)| f.clone()).unwrap_or_default();
    Ok(QuantReport {
        points: report,
        flow: FlowError::between(&flow(&reference), &flow(&quantized)),
    })
}

fn relative_rms(reference: &[f32], value: &[f32]) -> f64 {
    let (mut diff, mut norm) = (0f64, 0f64);
    for (&f, &q) in reference.iter().zip(value) {
        diff += (q as f64 - f as f64).powi(2);
        norm += (f as f64).powi(2);
    }
    (diff / norm.max(f64::MIN_POSITIVE)).sqrt()
}

/// The group a quantization point belongs to for the sensitivity search: one group per encoder layer, per
/// strip-correlation convolution, per pyramid level, and per part of the update block.
pub fn point_group(name: &str) -> String {
    let parts: Vec<&str> = name.split('.').collect();
    match parts.as_slice() {
        ["fnet" | "cnet", layer, ..] => format!("{}.{layer}", parts[0]),
        ["corr", level, ..] => format!("corr.{level}"),
        ["update_block", part @ ("flow_head" | "encoder"), layer, ..] => {
            format!("update_block.{part}.{layer}")
        }
        ["update_block", part, ..] => format!("update_block.{part}"),
        [first, second, ..] => format!("{first}.{second}"),
        _ => name.into(),
    }
}

/// How much simulating int8 at one group of points alone (an f32 run whose tensors at those points are
/// rounded to the int8 codes of the model file's int8 section) moves the flow away from the f32 flow,
/// on each pair; the group `all` simulates every point. Groups in name order, then `all`.
pub fn sensitivity(
    model_bytes: &[u8],
    pairs: &[(Image, Image)],
    options: SessionOptions,
) -> Result<Vec<(String, Vec<FlowError>)>> {
    let weights = WeightFile::parse(model_bytes)?;
    let section = weights.int8.clone().ok_or_else(|| {
        invalid("the model has no int8 section to measure: make one with `csflow quantize`")
    })?;
    let model = Model::from_bytes_for(model_bytes, &[crate::Precision::F32])?;
    let mut session = Session::observing(
        &model,
        SessionOptions {
            precision: crate::Precision::F32,
            ..options
        },
    )?;
    let mut run = |pair: &(Image, Image), simulator: Option<&Simulator>| -> Result<Vec<f32>> {
        let (a, b) = pair;
        let mut flow = vec![0f32; a.width * a.height * 2];
        let mut out = FlowOutput::dense(&mut flow, a.width);
        session.run_observed(a, b, &mut out, simulator.map(|s| s as &dyn Observer))?;
        Ok(flow)
    };
    let reference: Vec<Vec<f32>> = pairs.iter().map(|p| run(p, None)).collect::<Result<_>>()?;
    let mut groups: BTreeMap<String, BTreeMap<String, Vec<Quant>>> = BTreeMap::new();
    for (name, q) in &section.points {
        groups
            .entry(point_group(name))
            .or_default()
            .insert(name.clone(), q.clone());
    }
    let mut all = groups.clone().into_iter();
    groups.insert(
        "~all".into(),
        all.by_ref().flat_map(|(_, points)| points).collect(),
    );
    let mut out = Vec::new();
    for (group, points) in groups {
        let simulator = Simulator { points };
        let errors = pairs
            .iter()
            .zip(&reference)
            .map(|(p, f)| Ok(FlowError::between(f, &run(p, Some(&simulator))?)))
            .collect::<Result<_>>()?;
        out.push((group.trim_start_matches('~').to_string(), errors));
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A search over made-up errors: `a` in f32 helps, then `b` would only make it worse.
    #[test]
    fn the_search_stops_when_no_layer_lowers_the_error() {
        let evaluate = |float: &BTreeSet<String>| -> Result<(FlowError, f64)> {
            let mean = match (float.contains("a"), float.contains("b")) {
                (false, false) => 1.0,
                (true, false) => 0.5,
                (false, true) => 0.9,
                (true, true) => 0.6,
            };
            let error = FlowError {
                mean,
                p99: 10.0 * mean,
                max: 20.0 * mean,
            };
            Ok((error, 0.0))
        };
        let (float, log, _) = search_float_layers(evaluate, &["b", "a"], (0.1, 1.0)).unwrap();
        assert_eq!(float, BTreeSet::from(["a".to_string()]));
        assert!(log.contains("+ a in f32") && !log.contains("+ b") && log.contains("not met"));
    }
}

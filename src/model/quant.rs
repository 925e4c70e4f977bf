//! The int8 profile's quantization: named quantization points (tensors, or channel ranges of one, whose
//! codes share a scale and zero point), their calibration on f32 runs, the quantized convolutions, and
//! the `int8.` section of a model file that stores both.

use crate::error::{format_error, Result};
use crate::kernels::{Element, Layout, Quant};
use safetensors::{Dtype, SafeTensors};
use std::collections::{BTreeMap, BTreeSet};
use std::sync::Mutex;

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

/// Real value ranges seen at each quantization point (one, or one per channel).
pub type Ranges = BTreeMap<String, Vec<(f32, f32)>>;

/// Symmetric per-output-channel int8 codes of `weight` (`[cout, cin, taps]`) with the input channels'
/// scales folded in, and the bias in the resulting units.
pub fn quantize_conv(
    shape: [usize; 4],
    weight: &[f32],
    bias: &[f32],
    input_scales: &[f32],
) -> QuantizedConv {
    let [cout, cin, kh, kw] = shape;
    let taps = kh * kw;
    let mut codes = vec![0i8; weight.len()];
    let mut scale = vec![0f32; cout];
    let mut bias_q = vec![0i32; cout];
    for o in 0..cout {
        let filter = &weight[o * cin * taps..(o + 1) * cin * taps];
        let folded = |k: usize| filter[k] as f64 * input_scales[k / taps] as f64;
        let max = (0..cin * taps).fold(0f64, |m, k| m.max(folded(k).abs()));
        let s = if max > 0.0 { max / 127.0 } else { 1.0 };
        for k in 0..cin * taps {
            codes[o * cin * taps + k] = (folded(k) / s).round().clamp(-127.0, 127.0) as i8;
        }
        scale[o] = s as f32;
        bias_q[o] = (bias[o] as f64 / s as f32 as f64)
            .round()
            .clamp(-BIAS_LIMIT as f64, BIAS_LIMIT as f64) as i32;
    }
    QuantizedConv {
        shape,
        codes,
        scale,
        bias: bias_q,
    }
}

/// Watches the tensors at the quantization points while a network runs (calibration, error reports).
pub trait Observer: Sync {
    /// `values`: the real values of the point's channel range, pixel by pixel, `channels` per pixel
    /// when the point is quantized per channel, else 1.
    fn record(&self, name: &str, values: &[f32], channels: usize);
    /// The quantization (one, or one per channel) to round the point's values to, when this observer
    /// simulates int8 at that point in a float run.
    fn simulated(&self, _name: &str) -> Option<Vec<Quant>> {
        None
    }
}

/// Simulates int8 at some points of an f32 run (rounding their values to the points' codes), to
/// measure how much each point alone adds to the flow error.
pub struct Simulator {
    pub points: BTreeMap<String, Vec<Quant>>,
}

impl Observer for Simulator {
    fn record(&self, _: &str, _: &[f32], _: usize) {}
    fn simulated(&self, name: &str) -> Option<Vec<Quant>> {
        self.points.get(name).cloned()
    }
}

/// The real values of view `l` of `data`, pixel by pixel.
pub fn decoded<T: Element>(data: &[T], l: Layout) -> Vec<f32> {
    (0..l.pixels())
        .flat_map(|p| {
            data[p * l.stride + l.offset..][..l.c]
                .iter()
                .map(move |v| v.decode(l.q))
        })
        .collect()
}

/// Counts of observed values by magnitude: the bin of `v` is its float bits' exponent and first 4
/// mantissa bits (16 bins per octave), so binning is exact and cheap and quantiles are within 4.4%.
#[derive(Clone)]
struct Histogram {
    negative: Vec<u64>,
    positive: Vec<u64>,
    count: u64,
    min: f32,
    max: f32,
}

const BIN_SHIFT: u32 = 19;
const BINS: usize = 1 << (31 - BIN_SHIFT);

impl Histogram {
    fn new() -> Histogram {
        Histogram {
            negative: vec![0; BINS],
            positive: vec![0; BINS],
            count: 0,
            min: f32::INFINITY,
            max: f32::NEG_INFINITY,
        }
    }

    fn add(&mut self, values: &[f32]) {
        for &v in values {
            let bin = ((v.to_bits() & 0x7fff_ffff) >> BIN_SHIFT) as usize;
            if v < 0.0 {
                self.negative[bin] += 1;
            } else {
                self.positive[bin] += 1;
            }
            self.min = self.min.min(v);
            self.max = self.max.max(v);
        }
        self.count += values.len() as u64;
    }

    /// The magnitude above which at most `tail` values of `bins` lie (the upper edge of the bin where
    /// the count from the top passes `tail`), or 0 when the side is empty within `tail`.
    fn edge(bins: &[u64], tail: u64) -> f32 {
        let mut above = 0;
        for b in (0..BINS).rev() {
            above += bins[b];
            if above > tail {
                return f32::from_bits(((b as u32 + 1) << BIN_SHIFT).min(0x7f7f_ffff));
            }
        }
        0.0
    }

    /// The range holding all but a fraction `clip` of the values at each end.
    fn range(&self, clip: f64) -> (f32, f32) {
        let tail = (clip * self.count as f64) as u64;
        let lo = -Histogram::edge(&self.negative, tail);
        let hi = Histogram::edge(&self.positive, tail);
        (lo.max(self.min), hi.min(self.max))
    }
}

/// Records the distribution of every point (or of each of its channels) over calibration runs of the
/// f32 network.
#[derive(Default)]
pub struct Calibrator {
    histograms: Mutex<BTreeMap<String, Vec<Histogram>>>,
}

impl Observer for Calibrator {
    fn record(&self, name: &str, values: &[f32], channels: usize) {
        let mut all = self.histograms.lock().unwrap_or_else(|e| e.into_inner());
        let h = all
            .entry(name.to_string())
            .or_insert_with(|| vec![Histogram::new(); channels]);
        if channels == 1 {
            h[0].add(values);
            return;
        }
        let mut column = Vec::with_capacity(values.len() / channels);
        for (c, hc) in h.iter_mut().enumerate() {
            column.clear();
            column.extend(values.iter().skip(c).step_by(channels));
            hc.add(&column);
        }
    }
}

impl Calibrator {
    /// Each point's range, clipping a fraction `clip` of its values at each end (0: min and max).
    pub fn ranges(&self, clip: f64) -> Ranges {
        let all = self.histograms.lock().unwrap_or_else(|e| e.into_inner());
        all.iter()
            .map(|(name, h)| (name.clone(), h.iter().map(|h| h.range(clip)).collect()))
            .collect()
    }
}

/// Keeps every observed tensor, in order (to compare a quantized run with the f32 run).
#[derive(Default)]
pub struct Recorder {
    pub tensors: Mutex<Vec<(String, Vec<f32>)>>,
}

impl Observer for Recorder {
    fn record(&self, name: &str, values: &[f32], _: usize) {
        let mut t = self.tensors.lock().unwrap_or_else(|e| e.into_inner());
        t.push((name.to_string(), values.to_vec()));
    }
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

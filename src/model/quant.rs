//! The int8 profile's quantization: named quantization points (tensors, or channel ranges of one, whose
//! codes share a scale and zero point), their calibration on f32 runs and the quantized convolutions;
//! the `int8.` section of a model file that stores both is `weights::int8`.

use crate::kernels::{Element, Layout, Quant};
pub use crate::weights::int8::{Int8Section, QuantizedConv, BIAS_LIMIT, PREFIX};
use std::collections::BTreeMap;
use std::sync::Mutex;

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
    /// More values of the occurrence of `name` recorded last (a point computed a band at a time).
    fn record_more(&self, name: &str, values: &[f32], channels: usize) {
        self.record(name, values, channels);
    }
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
    fn record_more(&self, name: &str, values: &[f32], _: usize) {
        let mut t = self.tensors.lock().unwrap_or_else(|e| e.into_inner());
        let last = t.iter().rposition(|(n, _)| n == name);
        match last {
            Some(i) => t[i].1.extend_from_slice(values),
            None => t.push((name.to_string(), values.to_vec())),
        }
    }
}

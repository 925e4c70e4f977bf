//! How the network's convolutions are made for each precision: f32 and f16 from the float weights
//! (BatchNorm folded in), int8 from the model file's int8 section or, when quantizing, from the float
//! weights and calibrated ranges — one structural description of the network serves all three.

use super::corr::CorrElement;
use super::quant::{quantize_conv, Int8Section, QuantizedConv, Ranges};
use crate::error::{format_error, Result};
use crate::kernels::conv::ConvElement;
use crate::kernels::dotconv::{channels_last, PackedDot};
use crate::kernels::{ConvShape, Element, PackedConv, Quant};
use crate::weights::WeightFile;
use half::f16;
use std::cell::RefCell;
use std::collections::{BTreeMap, BTreeSet};

const BN_EPS: f64 = 1e-5;

/// Where the int8 quantization comes from while a network is built.
pub enum QuantSource<'a> {
    /// f32 and f16: every point is the identity.
    Float,
    /// An int8 model file's section.
    Load(&'a Int8Section),
    /// Quantizing: points from calibrated ranges, convolutions from the float weights, and the layers
    /// kept out of int8.
    Quantize(&'a Ranges, &'a BTreeSet<String>),
}

/// What a network is built from. Problems (a missing int8 tensor, an uncalibrated point) are collected
/// rather than panicking, and reported by `finish`.
pub struct Builder<'a> {
    pub weights: &'a WeightFile,
    source: QuantSource<'a>,
    made: RefCell<Int8Section>,
    error: RefCell<Option<String>>,
    /// Input channels whose weights `folded` zeroes, by convolution (their part is computed in float).
    excluded: RefCell<BTreeMap<String, std::ops::Range<usize>>>,
}

/// One convolution of the architecture: its state_dict name, geometry, and BatchNorm to fold.
pub struct ConvSpec<'s> {
    pub name: &'s str,
    pub shape: ConvShape,
    pub has_bias: bool,
    pub bn: Option<&'s str>,
}

impl<'a> Builder<'a> {
    pub fn new(weights: &'a WeightFile, source: QuantSource<'a>) -> Builder<'a> {
        Builder {
            weights,
            source,
            made: RefCell::default(),
            error: RefCell::default(),
            excluded: RefCell::default(),
        }
    }

    fn fail(&self, message: String) {
        self.error.borrow_mut().get_or_insert(message);
    }

    /// The quantization of a calibrated point.
    pub fn point(&self, name: &str) -> Quant {
        self.points(name, 1)[0]
    }

    /// The per-channel quantization of a calibrated point with `channels` channels.
    pub fn channel_points(&self, name: &str, channels: usize) -> Vec<Quant> {
        self.points(name, channels)
    }

    fn points(&self, name: &str, channels: usize) -> Vec<Quant> {
        let q = match self.source {
            QuantSource::Float => return vec![Quant::IDENTITY; channels],
            QuantSource::Load(section) => section.points.get(name).cloned(),
            QuantSource::Quantize(ranges, _) => ranges
                .get(name)
                .map(|r| r.iter().map(|&(lo, hi)| Quant::covering(lo, hi)).collect()),
        };
        let q = match q {
            Some(q) if q.len() == channels => q,
            // One quantization shared by every channel: how files made before a point was
            // calibrated per channel hold it.
            Some(q) if q.len() == 1 => vec![q[0]; channels],
            found => {
                self.fail(match found {
                    Some(q) => format!(
                        "int8 quantization point `{name}` has {} quantizations, expected {channels}",
                        q.len()
                    ),
                    None => format!("int8 quantization point `{name}` is missing"),
                });
                vec![Quant::IDENTITY; channels]
            }
        };
        self.made
            .borrow_mut()
            .points
            .insert(name.to_string(), q.clone());
        q
    }

    /// The name of the point handed out as `q`, for messages.
    fn point_name(&self, q: &[Quant]) -> String {
        let made = self.made.borrow();
        match made.points.iter().find(|(_, p)| p.as_slice() == q) {
            Some((name, _)) => format!("`{}point.{name}`", super::quant::PREFIX),
            None => "(a fixed-range point)".into(),
        }
    }

    /// Whether the int8 network computes layer `name` in float (see `Int8Section::float`); never in
    /// the float profiles, which have no choice to make.
    pub fn keeps_float(&self, name: &str) -> bool {
        let keep = match self.source {
            QuantSource::Float => return false,
            QuantSource::Load(section) => section.float.contains(name),
            QuantSource::Quantize(_, float) => float.contains(name),
        };
        if keep {
            self.made.borrow_mut().float.insert(name.to_string());
        }
        keep
    }

    /// From now on, `folded` gives convolution `conv` zero weights on input `channels` (the int8
    /// network computes their part in float).
    pub fn exclude_inputs(&self, conv: &str, channels: std::ops::Range<usize>) {
        self.excluded
            .borrow_mut()
            .insert(conv.to_string(), channels);
    }

    /// A point whose range the network fixes (tanh and sigmoid outputs, the normalised image).
    pub fn fixed(&self, lo: f32, hi: f32) -> Quant {
        match self.source {
            QuantSource::Float => Quant::IDENTITY,
            _ => Quant::covering(lo, hi),
        }
    }

    /// The float weights of a convolution with its BatchNorm folded in (in f64):
    /// `w' = w·γ/√(σ²+ε)`, `b' = (b − μ)·γ/√(σ²+ε) + β`.
    pub fn folded(&self, spec: &ConvSpec) -> (Vec<f32>, Vec<f32>) {
        let w = self.weights;
        let mut weight = w.get(&format!("{}.weight", spec.name)).to_vec();
        let mut bias = if spec.has_bias {
            w.get(&format!("{}.bias", spec.name)).to_vec()
        } else {
            vec![0.0; spec.shape.cout]
        };
        if let Some(bn) = spec.bn {
            let field = |f: &str| w.get(&format!("{bn}.{f}"));
            let (gamma, beta, mean, var) = (
                field("weight"),
                field("bias"),
                field("running_mean"),
                field("running_var"),
            );
            let per_out = weight.len() / spec.shape.cout;
            for o in 0..spec.shape.cout {
                let scale = gamma[o] as f64 / (var[o] as f64 + BN_EPS).sqrt();
                weight[o * per_out..(o + 1) * per_out]
                    .iter_mut()
                    .for_each(|v| *v = (*v as f64 * scale) as f32);
                bias[o] = ((bias[o] as f64 - mean[o] as f64) * scale + beta[o] as f64) as f32;
            }
        }
        if let Some(channels) = self.excluded.borrow().get(spec.name) {
            let (cin, taps) = (spec.shape.cin, spec.shape.taps());
            for filter in weight.chunks_exact_mut(cin * taps) {
                filter[channels.start * taps..channels.end * taps].fill(0.0);
            }
        }
        (weight, bias)
    }

    /// The int8 codes of a convolution whose input channels are quantized as `input` (per channel).
    fn quantized(&self, spec: &ConvSpec, input: &[Quant]) -> QuantizedConv {
        let s = spec.shape;
        let shape = [s.cout, s.cin, s.kh, s.kw];
        let conv = match self.source {
            QuantSource::Load(section) => match section.convs.get(spec.name) {
                Some(c) if c.shape == shape => c.clone(),
                found => {
                    self.fail(match found {
                        Some(c) => format!(
                            "int8 convolution `{}` has shape {:?}, expected {shape:?}",
                            spec.name, c.shape
                        ),
                        None => format!("int8 convolution `{}` is missing", spec.name),
                    });
                    quantize_conv(
                        shape,
                        &vec![0.0; s.cout * s.cin * s.taps()],
                        &vec![0.0; s.cout],
                        &vec![1.0; s.cin],
                    )
                }
            },
            _ => {
                let (weight, bias) = self.folded(spec);
                let scales: Vec<f32> = input.iter().map(|q| q.scale).collect();
                quantize_conv(shape, &weight, &bias, &scales)
            }
        };
        self.made
            .borrow_mut()
            .convs
            .insert(spec.name.to_string(), conv.clone());
        conv
    }

    /// The int8 section this build used (for writing a quantized model), or the first problem met.
    pub fn finish(self) -> Result<Int8Section> {
        match self.error.into_inner() {
            Some(message) => Err(format_error(message)),
            None => Ok(self.made.into_inner()),
        }
    }
}

/// Per-channel quantization of an input made of channel groups `(quantization, channels)`.
fn per_channel(groups: &[(Quant, usize)]) -> Vec<Quant> {
    groups
        .iter()
        .flat_map(|&(q, c)| std::iter::repeat_n(q, c))
        .collect()
}

/// Element types a whole network can be built for.
pub trait NetElement: ConvElement + CorrElement {
    /// The convolution `spec` reading an input quantized per channel group as `input`, writing `out`.
    fn conv(
        b: &Builder,
        spec: &ConvSpec,
        input: &[(Quant, usize)],
        out: &[Quant],
    ) -> PackedConv<Self>;
    /// `conv` (named `name`) with its real output multiplied by `factor`.
    fn scaled(b: &Builder, name: &str, conv: PackedConv<Self>, factor: f32) -> PackedConv<Self>;
    /// The convolution `spec`, reading an input quantized as `input`, computed as dot products into
    /// reals (see `dotconv`).
    fn dot_conv(b: &Builder, spec: &ConvSpec, input: Quant) -> PackedDot<Self>;
}

/// The float types: weights from the file with BatchNorm folded, no quantization.
macro_rules! float_net_element {
    ($t:ty) => {
        impl NetElement for $t {
            fn conv(
                b: &Builder,
                spec: &ConvSpec,
                _: &[(Quant, usize)],
                _: &[Quant],
            ) -> PackedConv<$t> {
                let (weight, bias) = b.folded(spec);
                PackedConv::pack(spec.shape, &weight, Some(&bias))
            }
            fn scaled(
                _: &Builder,
                _: &str,
                mut conv: PackedConv<$t>,
                factor: f32,
            ) -> PackedConv<$t> {
                conv.scale_weights(factor);
                conv
            }
            fn dot_conv(b: &Builder, spec: &ConvSpec, _: Quant) -> PackedDot<$t> {
                let (weight, bias) = b.folded(spec);
                PackedDot {
                    shape: spec.shape,
                    weights: channels_last(&spec.shape, &weight)
                        .into_iter()
                        .map(|v| <$t>::encode(v, Quant::IDENTITY))
                        .collect(),
                    weight_q: vec![Quant::IDENTITY; spec.shape.cout],
                    bias,
                }
            }
        }
    };
}
float_net_element!(f32);
float_net_element!(f16);

impl NetElement for u8 {
    /// Input channels are padded to a multiple of four with zero weights.
    fn conv(
        b: &Builder,
        spec: &ConvSpec,
        input: &[(Quant, usize)],
        out: &[Quant],
    ) -> PackedConv<u8> {
        let input = per_channel(input);
        assert_eq!(
            input.len(),
            spec.shape.cin,
            "input quantization of `{}`",
            spec.name
        );
        let q = b.quantized(spec, &input);
        let s = spec.shape;
        let cin = s.cin.next_multiple_of(u8::CHANNEL_MULTIPLE);
        let taps = s.taps();
        let mut codes = vec![0i8; s.cout * cin * taps];
        for (o, filter) in q.codes.chunks_exact(s.cin * taps).enumerate() {
            codes[o * cin * taps..o * cin * taps + s.cin * taps].copy_from_slice(filter);
        }
        let mut zeros: Vec<i32> = input.iter().map(|q| q.zero).collect();
        zeros.resize(cin, 0);
        let shape = ConvShape { cin, ..s };
        PackedConv::pack_quantized(shape, &codes, &q.scale, &q.bias, &zeros, out).unwrap_or_else(
            |e| {
                b.fail(format!(
                    "int8 convolution `{}` writing point {}: {e}",
                    spec.name,
                    b.point_name(out)
                ));
                unit_scaled(shape, &codes, &zeros, out)
            },
        )
    }
    fn scaled(b: &Builder, name: &str, mut conv: PackedConv<u8>, factor: f32) -> PackedConv<u8> {
        if let Err(e) = conv.scale_output_pow2(factor) {
            b.fail(format!("int8 convolution `{name}`: {e}"));
        }
        conv
    }
    /// The int8 codes are stored offset by 128 (u8 with zero point 128); the input scale folded into
    /// them is divided out of each channel's scale, since `dot_real` multiplies by it again.
    fn dot_conv(b: &Builder, spec: &ConvSpec, input: Quant) -> PackedDot<u8> {
        let q = b.quantized(spec, &vec![input; spec.shape.cin]);
        PackedDot {
            shape: spec.shape,
            weights: channels_last(&spec.shape, &q.codes)
                .into_iter()
                .map(|c| (c as i32 + 128) as u8)
                .collect(),
            weight_q: q
                .scale
                .iter()
                .map(|&s| Quant {
                    scale: s / input.scale,
                    zero: 128,
                })
                .collect(),
            bias: q
                .bias
                .iter()
                .zip(&q.scale)
                .map(|(&b, &s)| b as f32 * s)
                .collect(),
        }
    }
}

/// A stand-in for an int8 convolution whose scales are unusable, so that building can go on to report
/// the problem (`Builder::finish` then fails, and the network is never run). Its weight scales equal
/// its output scales: every multiplier is exactly 1, and the output quantization is kept.
fn unit_scaled(shape: ConvShape, codes: &[i8], zeros: &[i32], out: &[Quant]) -> PackedConv<u8> {
    let scales: Vec<f32> = (0..shape.cout)
        .map(|o| out[if out.len() == 1 { 0 } else { o }].scale)
        .collect();
    let bias = vec![0; shape.cout];
    PackedConv::pack_quantized(shape, codes, &scales, &bias, zeros, out)
        .expect("a multiplier of 1 is representable")
}

/// Elements a buffer of `c` logical channels holds per pixel for element type `T`.
pub const fn stored_channels<T: ConvElement>(c: usize) -> usize {
    c.next_multiple_of(T::CHANNEL_MULTIPLE)
}

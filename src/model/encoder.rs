//! Feature and context encoders (RAFT's BasicEncoder): 7×7/2 stem, three stages of two residual blocks
//! (64, 96, 128 channels; stages 2 and 3 halve the resolution), and a 1×1 head to 256 channels.
//! The feature encoder uses instance normalisation and is shared by both frames; the context encoder
//! uses BatchNorm in eval mode, folded into its convolutions when the model loads.

use crate::kernels::ops::{add_relu, instance_norm};
use crate::kernels::{conv2d, ConvShape, Isa, Layout, PackedConv};
use crate::weights::{WeightFile, ENCODER_BLOCKS};

const EPS: f32 = 1e-5;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Norm {
    /// Per-image, per-channel statistics at run time (`fnet`).
    Instance,
    /// Eval-mode BatchNorm, folded into the preceding convolution (`cnet`).
    Batch,
}

struct ResidualBlock {
    conv1: PackedConv,
    conv2: PackedConv,
    downsample: Option<PackedConv>,
}

pub struct Encoder {
    norm: Norm,
    stem: PackedConv,
    blocks: Vec<ResidualBlock>,
    head: PackedConv,
}

/// Loads a convolution, folding `bn` (a BatchNorm key prefix) into it when given:
/// `w' = w·γ/√(σ²+ε)`, `b' = (b − μ)·γ/√(σ²+ε) + β`, computed in f64.
pub(crate) fn load_conv(
    w: &WeightFile,
    name: &str,
    shape: ConvShape,
    has_bias: bool,
    bn: Option<&str>,
) -> PackedConv {
    let mut weight = w.get(&format!("{name}.weight")).to_vec();
    let mut bias = if has_bias {
        w.get(&format!("{name}.bias")).to_vec()
    } else {
        vec![0.0; shape.cout]
    };
    if let Some(bn) = bn {
        let field = |f: &str| w.get(&format!("{bn}.{f}"));
        let (gamma, beta, mean, var) = (
            field("weight"),
            field("bias"),
            field("running_mean"),
            field("running_var"),
        );
        let per_out = weight.len() / shape.cout;
        for o in 0..shape.cout {
            let scale = gamma[o] as f64 / (var[o] as f64 + EPS as f64).sqrt();
            weight[o * per_out..(o + 1) * per_out]
                .iter_mut()
                .for_each(|v| *v = (*v as f64 * scale) as f32);
            bias[o] = ((bias[o] as f64 - mean[o] as f64) * scale + beta[o] as f64) as f32;
        }
    }
    PackedConv::pack(shape, &weight, Some(&bias))
}

impl Encoder {
    pub fn load(w: &WeightFile, net: &str, norm: Norm) -> Encoder {
        let batch = |name: String| (norm == Norm::Batch).then_some(name);
        let stem_bn = batch(format!("{net}.norm1"));
        let stem = load_conv(
            w,
            &format!("{net}.conv1"),
            ConvShape::new(64, 3, 7, 7, 2, 3, 3),
            true,
            stem_bn.as_deref(),
        );
        let blocks = ENCODER_BLOCKS
            .iter()
            .map(|&(layer, index, cin, cout, stride)| {
                let b = format!("{net}.layer{layer}.{index}");
                let conv = |name: &str, shape, bn: &str| {
                    load_conv(
                        w,
                        &format!("{b}.{name}"),
                        shape,
                        true,
                        batch(format!("{b}.{bn}")).as_deref(),
                    )
                };
                ResidualBlock {
                    conv1: conv(
                        "conv1",
                        ConvShape::new(cout, cin, 3, 3, stride, 1, 1),
                        "norm1",
                    ),
                    conv2: conv("conv2", ConvShape::new(cout, cout, 3, 3, 1, 1, 1), "norm2"),
                    // `norm3` and `downsample.1` are one module in the reference; loading a state_dict
                    // leaves it with the values stored under `downsample.1` (copied last).
                    downsample: (stride == 2).then(|| {
                        conv(
                            "downsample.0",
                            ConvShape::new(cout, cin, 1, 1, 2, 0, 0),
                            "downsample.1",
                        )
                    }),
                }
            })
            .collect();
        let head = load_conv(
            w,
            &format!("{net}.conv2"),
            ConvShape::new(256, 128, 1, 1, 1, 0, 0),
            true,
            None,
        );
        Encoder {
            norm,
            stem,
            blocks,
            head,
        }
    }

    /// Elements of each of the three scratch buffers `run` needs for a padded `h × w` image.
    pub fn scratch_len(h: usize, w: usize) -> usize {
        (h / 2) * (w / 2) * 64
    }

    /// Normalised conv: with BatchNorm the affine part is already in the weights and ReLU is fused.
    fn conv_norm(
        &self,
        isa: Isa,
        conv: &PackedConv,
        input: &[f32],
        il: Layout,
        out: &mut [f32],
        relu: bool,
    ) -> Layout {
        let (h, w) = conv.shape.output_size(il.h, il.w);
        let ol = Layout::dense(h, w, conv.shape.cout);
        match self.norm {
            Norm::Batch => conv2d(isa, conv.weights(), input, il, out, ol, relu),
            Norm::Instance => {
                conv2d(isa, conv.weights(), input, il, out, ol, false);
                instance_norm(&mut out[..ol.span()], ol, EPS, relu);
            }
        }
        ol
    }

    /// Encodes a normalised, padded image (`il`, 3 channels) into `out` (`ol`: 256 channels at 1/8 size).
    pub fn run(
        &self,
        isa: Isa,
        image: &[f32],
        il: Layout,
        scratch: [&mut [f32]; 3],
        out: &mut [f32],
        ol: Layout,
    ) {
        let [mut x, mut t1, t2] = scratch;
        let mut xl = self.conv_norm(isa, &self.stem, image, il, x, true);
        for block in &self.blocks {
            let yl = self.conv_norm(isa, &block.conv1, x, xl, t1, true);
            let yl = self.conv_norm(isa, &block.conv2, t1, yl, t2, true);
            match &block.downsample {
                None => add_relu(&mut x[..xl.span()], &t2[..yl.span()]),
                Some(down) => {
                    self.conv_norm(isa, down, x, xl, t1, false);
                    add_relu(&mut t1[..yl.span()], &t2[..yl.span()]);
                    std::mem::swap(&mut x, &mut t1);
                }
            }
            xl = yl;
        }
        conv2d(isa, self.head.weights(), x, xl, out, ol, false);
    }
}

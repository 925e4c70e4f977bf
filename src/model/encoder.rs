//! Feature and context encoders (RAFT's BasicEncoder): 7×7/2 stem, three stages of two residual blocks
//! (64, 96, 128 channels; stages 2 and 3 halve the resolution), and a 1×1 head to 256 channels.
//! The feature encoder uses instance normalisation and is shared by both frames; the context encoder
//! uses BatchNorm in eval mode, folded into its convolutions when the model loads.

use super::build::{stored_channels, Builder, ConvSpec, NetElement};
use super::ctx::Ctx;
use crate::kernels::ops::{add_relu, instance_norm};
use crate::kernels::{ConvShape, Layout, PackedConv, Quant};
use crate::weights::ENCODER_BLOCKS;

const EPS: f32 = 1e-5;

/// Output rows per band of an in-place convolution (`Ctx::conv2d_in_place`).
const BAND_ROWS: usize = 8;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Norm {
    /// Per-image, per-channel statistics at run time (`fnet`).
    Instance,
    /// Eval-mode BatchNorm, folded into the preceding convolution (`cnet`).
    Batch,
}

/// A convolution followed by its normalisation. Quantization points: the convolution's output (named
/// after it) and, for instance norm, the normalised output (named after the norm).
struct Stage<T: NetElement> {
    conv: PackedConv<T>,
    name: String,
    /// With instance norm, the convolution's output is quantized per channel: its channels' scales
    /// differ widely and normalisation would magnify the small ones' rounding.
    conv_q: Vec<Quant>,
    norm: String,
    norm_q: Quant,
}

struct ResidualBlock<T: NetElement> {
    conv1: Stage<T>,
    conv2: Stage<T>,
    downsample: Option<Stage<T>>,
    /// Point of the block's output `relu(x + y)`.
    name: String,
    out_q: Quant,
}

pub struct Encoder<T: NetElement> {
    /// The quantization of the normalised image it reads.
    pub input_q: Quant,
    norm: Norm,
    stem: Stage<T>,
    blocks: Vec<ResidualBlock<T>>,
    head: PackedConv<T>,
    head_name: String,
}

impl<T: NetElement> Encoder<T> {
    /// `input` is the quantization of the normalised image; the head writes `head_q`.
    pub fn load(b: &Builder, net: &str, norm: Norm, input: Quant, head_q: Quant) -> Encoder<T> {
        let stage = |name: String, norm_name: String, shape, x: Quant| {
            let bn = (norm == Norm::Batch).then_some(norm_name.as_str());
            let spec = ConvSpec {
                name: &name,
                shape,
                has_bias: true,
                bn,
            };
            let conv_q = match norm {
                Norm::Batch => vec![b.point(&name)],
                Norm::Instance => b.channel_points(&name, shape.cout),
            };
            let conv = T::conv(b, &spec, &[(x, shape.cin)], &conv_q);
            let norm_q = match norm {
                Norm::Batch => conv.out_q,
                Norm::Instance => b.point(&norm_name),
            };
            Stage {
                conv,
                name,
                conv_q,
                norm: norm_name,
                norm_q,
            }
        };
        let stem = stage(
            format!("{net}.conv1"),
            format!("{net}.norm1"),
            ConvShape::new(64, 3, 7, 7, 2, 3, 3),
            input,
        );
        let mut x = stem.norm_q;
        let mut blocks = Vec::new();
        for &(layer, index, cin, cout, stride) in &ENCODER_BLOCKS {
            let p = format!("{net}.layer{layer}.{index}");
            let conv1 = stage(
                format!("{p}.conv1"),
                format!("{p}.norm1"),
                ConvShape::new(cout, cin, 3, 3, stride, 1, 1),
                x,
            );
            let conv2 = stage(
                format!("{p}.conv2"),
                format!("{p}.norm2"),
                ConvShape::new(cout, cout, 3, 3, 1, 1, 1),
                conv1.norm_q,
            );
            // `norm3` and `downsample.1` are one module in the reference; loading a state_dict leaves
            // it with the values stored under `downsample.1` (copied last).
            let downsample = (stride == 2).then(|| {
                stage(
                    format!("{p}.downsample.0"),
                    format!("{p}.downsample.1"),
                    ConvShape::new(cout, cin, 1, 1, 2, 0, 0),
                    x,
                )
            });
            let out_q = b.point(&p);
            blocks.push(ResidualBlock {
                conv1,
                conv2,
                downsample,
                name: p,
                out_q,
            });
            x = out_q;
        }
        let head_name = format!("{net}.conv2");
        let head = T::conv(
            b,
            &ConvSpec {
                name: &head_name,
                shape: ConvShape::new(256, 128, 1, 1, 1, 0, 0),
                has_bias: true,
                bn: None,
            },
            &[(x, 128)],
            &[head_q],
        );
        Encoder {
            input_q: input,
            norm,
            stem,
            blocks,
            head,
            head_name,
        }
    }

    /// Elements of the two working buffers and of the band buffers `run` needs for a padded `h × w`
    /// image (a working buffer also holds the image: 64 channels at half size are 16 per pixel).
    pub fn scratch_len(h: usize, w: usize) -> [usize; 2] {
        let widest_row = (w / 2) * 64;
        const { assert!(Self::IMAGE_CHANNELS <= 16) };
        [(h / 2) * widest_row, 2 * BAND_ROWS * widest_row]
    }

    /// Elements of the layers' output (the head's input) for a padded `h × w` image (multiples of 8).
    pub fn layers_len(h: usize, w: usize) -> usize {
        let channels = ENCODER_BLOCKS[ENCODER_BLOCKS.len() - 1].3;
        (h / 8) * (w / 8) * channels
    }

    /// Channels of the image buffer the encoder reads.
    pub const IMAGE_CHANNELS: usize = stored_channels::<T>(3);

    /// Convolution, then normalisation.
    fn stage(
        &self,
        ctx: &Ctx,
        s: &Stage<T>,
        input: &[T],
        il: Layout,
        out: &mut [T],
        relu: bool,
    ) -> Layout {
        let ol = s.conv.output_layout(il.h, il.w);
        ctx.conv2d(s.conv.weights(), input, il, out, ol, self.fused_relu(relu));
        self.normalise(ctx, s, out, ol, relu)
    }

    /// `stage` for a same-size convolution whose output replaces its input in `data`.
    fn stage_in_place(
        &self,
        ctx: &Ctx,
        s: &Stage<T>,
        data: &mut [T],
        l: Layout,
        relu: bool,
        bands: &mut [T],
    ) -> Layout {
        let ol = s.conv.output_layout(l.h, l.w);
        ctx.conv2d_in_place(s.conv.weights(), data, l, ol, self.fused_relu(relu), bands);
        self.normalise(ctx, s, data, ol, relu)
    }

    /// With BatchNorm the affine part is in the weights and ReLU is fused into the convolution.
    fn fused_relu(&self, relu: bool) -> bool {
        relu && self.norm == Norm::Batch
    }

    /// The normalisation of a convolution's output `out` (`ol`): with instance norm, in place.
    fn normalise(&self, ctx: &Ctx, s: &Stage<T>, out: &mut [T], ol: Layout, relu: bool) -> Layout {
        match self.norm {
            Norm::Batch => {
                ctx.observe(&s.name, out, ol);
                ol
            }
            Norm::Instance => {
                ctx.observe_channels(&s.name, out, ol, &s.conv_q);
                instance_norm(
                    ctx.isa,
                    &mut out[..ol.span()],
                    ol,
                    &s.conv_q,
                    EPS,
                    relu,
                    s.norm_q,
                );
                let nl = ol.with_q(s.norm_q);
                ctx.observe(&s.norm, out, nl);
                nl
            }
        }
    }

    /// The layers before the head, on a normalised, padded image (`il`, at the start of the second
    /// working buffer), with two working buffers: the stem reads the image from the second and writes
    /// the first, a block's second convolution runs in place, and a downsampling block's two branches
    /// share the second buffer (each at most 3/8 of it), then the buffers swap. Their output (128
    /// channels at 1/8 size, the layout returned) ends at the start of the first buffer, since
    /// the buffers swap an even number of times; the rest of the scratch is then free.
    pub fn layers(&self, ctx: &Ctx, il: Layout, scratch: [&mut [T]; 3]) -> Layout {
        const { assert!(DOWNSAMPLING_BLOCKS.is_multiple_of(2)) };
        let [mut x, mut t, bands] = scratch;
        let mut xl = self.stage(ctx, &self.stem, t, il, x, true);
        for block in &self.blocks {
            let yl = self.stage(ctx, &block.conv1, x, xl, t, true);
            let (y, rest) = t.split_at_mut(yl.span());
            let yl = self.stage_in_place(ctx, &block.conv2, y, yl, true, bands);
            let out_l = yl.with_q(block.out_q);
            match &block.downsample {
                None => add_relu(ctx.isa, x, xl, y, yl, block.out_q),
                Some(down) => {
                    let dl = self.stage(ctx, down, x, xl, rest, false);
                    add_relu(ctx.isa, y, yl, rest, dl, block.out_q);
                    std::mem::swap(&mut x, &mut t);
                }
            }
            ctx.observe(&block.name, x, out_l);
            xl = out_l;
        }
        xl
    }

    /// The 1×1 head from the layers' output `x` (`xl`) into `out` (`ol`: 256 channels at 1/8 size).
    pub fn head(&self, ctx: &Ctx, x: &[T], xl: Layout, out: &mut [T], ol: Layout) {
        let hl = Layout {
            q: self.head.out_q,
            ..ol
        };
        ctx.conv2d(self.head.weights(), x, xl, out, hl, false);
        ctx.observe(&self.head_name, out, hl);
    }
}

/// Residual blocks with a stride-2 shortcut (each swaps the working buffers, see `Encoder::layers`).
const DOWNSAMPLING_BLOCKS: usize = {
    let (mut count, mut i) = (0, 0);
    while i < ENCODER_BLOCKS.len() {
        count += (ENCODER_BLOCKS[i].4 == 2) as usize;
        i += 1;
    }
    count
};

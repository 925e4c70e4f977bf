//! Feature and context encoders (RAFT's BasicEncoder): 7×7/2 stem, three stages of two residual blocks
//! (64, 96, 128 channels; stages 2 and 3 halve the resolution), and a 1×1 head to 256 channels.
//! The feature encoder uses instance normalisation and is shared by both frames; the context encoder
//! uses BatchNorm in eval mode, folded into its convolutions when the model loads.

use super::build::{stored_channels, Builder, ConvSpec, NetElement};
use super::ctx::{copy_rows, Ctx};
use crate::kernels::ops::{add_relu, instance_norm, normalise, Moments, NormStats};
use crate::kernels::winograd::BAND_ALIGNMENT;
use crate::kernels::{ConvShape, Layout, PackedConv, Quant};
use crate::weights::ENCODER_BLOCKS;
use std::ops::Range;

const EPS: f32 = 1e-5;

/// Output rows per band of an in-place convolution (`Ctx::conv2d_in_place`).
const BAND_ROWS: usize = 8;

/// Output rows per band of a half-resolution residual block run in bands (`Encoder::block_in_bands`).
const BLOCK_BAND_ROWS: usize = 64;

/// Rows of a band's first convolution computed past each side of the band: the second convolution
/// reads one, and a band must start on a Winograd tile row to hold exactly the whole tensor's values.
const HALO_ROWS: usize = BAND_ALIGNMENT;

/// Output rows per band of a downsampling shortcut recomputed in bands (`Encoder::shortcut_in_bands`).
const SHORTCUT_BAND_ROWS: usize = 8;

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

    /// `scratch_len` when the half-resolution blocks run in bands (`layers` with `banded`): the one
    /// whole half-resolution buffer, the second buffer, which holds the image, the blocks' bands, and
    /// later the first downsampling block's output, and the band buffers.
    pub fn banded_scratch_len(h: usize, w: usize) -> [usize; 3] {
        let widest_row = (w / 2) * 64;
        let quarter_row = (w / 4) * ENCODER_BLOCKS[FIRST_DOWNSAMPLING].3;
        let image = h * w * Self::IMAGE_CHANNELS;
        let blocks = (3 * BLOCK_BAND_ROWS + 2 * HALO_ROWS) * widest_row;
        let second = image.max((h / 4) * quarter_row).max(blocks);
        let bands = (2 * BAND_ROWS).max(SHORTCUT_BAND_ROWS) * quarter_row;
        [(h / 2) * widest_row, second, bands]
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

    /// Whether `layers` with `banded` reads the image from a buffer apart (the feature encoder's
    /// output, which its head writes last): then the first block, instead of computing its
    /// convolutions a third time around the instance norms, makes its input again from the image.
    pub fn reads_image_apart(&self, banded: bool) -> bool {
        banded && self.norm == Norm::Instance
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
    /// the buffers swap an even number of times; the rest of the scratch is then free. `banded`
    /// (`banded_scratch_len`'s buffers): the half-resolution blocks run in bands, so that the second
    /// buffer only needs to hold the first downsampling block's output; `image`, given with
    /// `banded` where `reads_image_apart` says so: the image is there, not in the second buffer.
    pub fn layers(
        &self,
        ctx: &Ctx,
        image: Option<&[T]>,
        il: Layout,
        scratch: [&mut [T]; 3],
        banded: bool,
    ) -> Layout {
        const { assert!(DOWNSAMPLING_BLOCKS.is_multiple_of(2)) };
        assert!(
            banded || image.is_none(),
            "an image apart is for the blocks in bands"
        );
        assert!(
            !banded || ctx.observer.is_none(),
            "observed runs keep whole tensors (Session::observing)"
        );
        let [mut x, mut t, bands] = scratch;
        let (mut xl, stem_stats) = match image {
            Some(image) => {
                let (l, stats) = self.stem_keeping_stats(ctx, image, il, x);
                (l, Some(stats))
            }
            None => (self.stage(ctx, &self.stem, t, il, x, true), None),
        };
        let mut stem_input = image
            .zip(stem_stats.as_ref())
            .map(|(image, stats)| StemInput { image, il, stats });
        let half_height = xl.h;
        for block in &self.blocks {
            let in_bands = banded && xl.h == half_height;
            if in_bands && block.downsample.is_none() {
                // Only the first block's input is the stem's output.
                let input = stem_input.take();
                xl = self.block_in_bands(ctx, block, x, xl, t, input);
                continue;
            }
            let yl = self.stage(ctx, &block.conv1, x, xl, t, true);
            let (y, rest) = t.split_at_mut(yl.span());
            let yl = self.stage_in_place(ctx, &block.conv2, y, yl, true, bands);
            let out_l = yl.with_q(block.out_q);
            match &block.downsample {
                None => add_relu(ctx.isa, x, xl, y, yl, block.out_q),
                Some(down) if in_bands => {
                    self.shortcut_in_bands(ctx, down, x, xl, y, yl, bands, block.out_q);
                    std::mem::swap(&mut x, &mut t);
                }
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

    /// A same-size residual block on `x` (`xl`) in place, a band of output rows at a time, with
    /// `memory` for its bands instead of a second whole tensor: a band's second convolution reads the
    /// first's output for its rows and `HALO_ROWS` more on each side, and a band's output is written
    /// back once the next band has read its input (`bands_in_place`). Instance norms need the whole
    /// tensor's statistics before any of it is normalised, so with them the bands are computed three
    /// times: for the first convolution's statistics, for the second's, and for the output; a block
    /// whose input can be made again from the image (`input`) computes them twice, keeping the second
    /// convolution's output in `x` and adding the remade input to it at the end. Every value is the
    /// one `layers` computes with two whole tensors.
    fn block_in_bands(
        &self,
        ctx: &Ctx,
        block: &ResidualBlock<T>,
        x: &mut [T],
        xl: Layout,
        memory: &mut [T],
        input: Option<StemInput<T>>,
    ) -> Layout {
        assert!(xl.is_dense());
        let row = xl.w * xl.c;
        let (window, slots) = memory.split_at_mut((BLOCK_BAND_ROWS + 2 * HALO_ROWS) * row);
        let (first, rest) = slots.split_at_mut(BLOCK_BAND_ROWS * row);
        let mut slots = [first, &mut rest[..BLOCK_BAND_ROWS * row]];
        let (conv1, conv2) = (&block.conv1, &block.conv2);
        let (l1, l2) = (
            conv1.conv.output_layout(xl.h, xl.w),
            conv2.conv.output_layout(xl.h, xl.w),
        );
        let instance = self.norm == Norm::Instance;
        let stats1 = instance.then(|| {
            self.band_stats(ctx, conv1, l1, BLOCK_BAND_ROWS, window, |rows, out| {
                ctx.conv2d_rows(conv1.conv.weights(), x, xl, out, l1, rows.clone(), false);
                l1.with_rows(rows.len())
            })
        });
        let stats1 = stats1.as_ref();
        let mut second = |x: &[T], rows: Range<usize>, out: &mut [T]| {
            self.second_conv_band(ctx, block, x, xl, rows, stats1, window, out)
        };
        match input.filter(|_| instance) {
            Some(input) => {
                let mut moments = Moments::new(l2);
                bands_in_place(x, xl.h, row, &mut slots, |x, rows, slot| {
                    let yl = second(x, rows.clone(), slot);
                    moments.add(ctx.isa, &slot[..yl.span()], rows.start * xl.w);
                });
                let stats2 = moments.stats::<T>(&conv2.conv_q, EPS);
                for rows in bands(xl.h, BLOCK_BAND_ROWS) {
                    let x0l = self.stem_rows(ctx, &input, rows.clone(), window);
                    let y = &mut x[rows.start * row..rows.end * row];
                    let yl = self.normalise_band(
                        ctx,
                        conv2,
                        y,
                        l2.with_rows(rows.len()),
                        Some(&stats2),
                        true,
                    );
                    add_relu(ctx.isa, y, yl, window, x0l, block.out_q);
                }
            }
            None => {
                let stats2 = instance.then(|| {
                    let band = |rows, out: &mut [T]| second(x, rows, out);
                    self.band_stats(ctx, conv2, l2, BLOCK_BAND_ROWS, slots[0], band)
                });
                bands_in_place(x, xl.h, row, &mut slots, |x, rows, slot| {
                    let yl = second(x, rows.clone(), slot);
                    let yl = self.normalise_band(ctx, conv2, slot, yl, stats2.as_ref(), true);
                    let band_x = &x[rows.start * row..rows.end * row];
                    add_relu(
                        ctx.isa,
                        slot,
                        yl,
                        band_x,
                        xl.with_rows(rows.len()),
                        block.out_q,
                    );
                });
            }
        }
        xl.with_q(block.out_q)
    }

    /// The stem on an image kept outside the working buffers, into `x`, its statistics kept for
    /// `stem_rows` (instance norm, without an observer: `instance_norm`'s steps, one by one).
    fn stem_keeping_stats(
        &self,
        ctx: &Ctx,
        image: &[T],
        il: Layout,
        x: &mut [T],
    ) -> (Layout, NormStats) {
        let stem = &self.stem;
        let sl = stem.conv.output_layout(il.h, il.w);
        let whole = |rows: Range<usize>, out: &mut [T]| {
            ctx.conv2d_rows(stem.conv.weights(), image, il, out, sl, rows, false);
            sl
        };
        let stats = self.band_stats(ctx, stem, sl, sl.h, x, whole);
        (
            self.normalise_band(ctx, stem, x, sl, Some(&stats), true),
            stats,
        )
    }

    /// Rows `rows` of the stem's normalised output, made again from the image, into `out`.
    fn stem_rows(
        &self,
        ctx: &Ctx,
        input: &StemInput<T>,
        rows: Range<usize>,
        out: &mut [T],
    ) -> Layout {
        let stem = &self.stem;
        let sl = stem.conv.output_layout(input.il.h, input.il.w);
        let bl = sl.with_rows(rows.len());
        ctx.conv2d_rows(
            stem.conv.weights(),
            input.image,
            input.il,
            out,
            sl,
            rows,
            false,
        );
        self.normalise_band(ctx, stem, out, bl, Some(input.stats), true)
    }

    /// The block's second convolution, normalised with `stats1`, for output rows `rows` into `out`
    /// (the band's layout returned): its input, the first convolution's output for the rows around
    /// them, goes to `window`.
    #[allow(clippy::too_many_arguments)]
    fn second_conv_band(
        &self,
        ctx: &Ctx,
        block: &ResidualBlock<T>,
        x: &[T],
        xl: Layout,
        rows: Range<usize>,
        stats1: Option<&NormStats>,
        window: &mut [T],
        out: &mut [T],
    ) -> Layout {
        let (conv1, conv2) = (&block.conv1, &block.conv2);
        let l1 = conv1.conv.output_layout(xl.h, xl.w);
        let top = rows.start.saturating_sub(HALO_ROWS);
        let bottom = (rows.end + HALO_ROWS).min(l1.h);
        let relu = self.fused_relu(true);
        ctx.conv2d_rows(conv1.conv.weights(), x, xl, window, l1, top..bottom, relu);
        let wl = l1.with_rows(bottom - top);
        let wl = self.normalise_band(ctx, conv1, window, wl, stats1, true);
        let l2 = conv2.conv.output_layout(wl.h, wl.w);
        let band = rows.start - top..rows.end - top;
        ctx.conv2d_rows(conv2.conv.weights(), window, wl, out, l2, band, relu);
        l2.with_rows(rows.len())
    }

    /// Normalises a band `l` of a stage's convolution output with the whole output's `stats`
    /// (instance norm; with BatchNorm, `None`, the band is already normalised).
    fn normalise_band(
        &self,
        ctx: &Ctx,
        s: &Stage<T>,
        data: &mut [T],
        l: Layout,
        stats: Option<&NormStats>,
        relu: bool,
    ) -> Layout {
        match stats {
            Some(stats) => {
                normalise(
                    ctx.isa,
                    &mut data[..l.span()],
                    l,
                    &s.conv_q,
                    stats,
                    relu,
                    s.norm_q,
                );
                l.with_q(s.norm_q)
            }
            None => l,
        }
    }

    /// A downsampling block's shortcut `down` of `x` (`xl`) added into the block's other branch `y`
    /// (`yl`), with ReLU, in place, encoded with `to`: the shortcut's 1×1 convolution is
    /// recomputed a band of rows at a time in `band` (twice with instance norm: once for the
    /// statistics), so that it needs no whole tensor.
    #[allow(clippy::too_many_arguments)]
    fn shortcut_in_bands(
        &self,
        ctx: &Ctx,
        down: &Stage<T>,
        x: &[T],
        xl: Layout,
        y: &mut [T],
        yl: Layout,
        band: &mut [T],
        to: Quant,
    ) {
        let dl = down.conv.output_layout(xl.h, xl.w);
        let row = dl.w * dl.c;
        let shortcut = |rows: Range<usize>, out: &mut [T]| {
            ctx.conv2d_rows(down.conv.weights(), x, xl, out, dl, rows.clone(), false);
            dl.with_rows(rows.len())
        };
        let stats = (self.norm == Norm::Instance)
            .then(|| self.band_stats(ctx, down, dl, SHORTCUT_BAND_ROWS, band, shortcut));
        for rows in bands(dl.h, SHORTCUT_BAND_ROWS) {
            let y_band = &mut y[rows.start * row..rows.end * row];
            let bl = shortcut(rows, band);
            let bl = self.normalise_band(ctx, down, band, bl, stats.as_ref(), false);
            add_relu(ctx.isa, y_band, yl.with_rows(bl.h), band, bl, to);
        }
    }

    /// The statistics of stage `s`'s convolution output (`l`), computed by `band(rows, out)` a band
    /// of `band_rows` rows at a time into `out` (the band's layout returned).
    fn band_stats(
        &self,
        ctx: &Ctx,
        s: &Stage<T>,
        l: Layout,
        band_rows: usize,
        out: &mut [T],
        mut band: impl FnMut(Range<usize>, &mut [T]) -> Layout,
    ) -> NormStats {
        let mut moments = Moments::new(l);
        for rows in bands(l.h, band_rows) {
            let first = rows.start * l.w;
            let bl = band(rows, out);
            moments.add(ctx.isa, &out[..bl.span()], first);
        }
        moments.stats::<T>(&s.conv_q, EPS)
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

/// What the first half-resolution block's input is made from: the image (`il`) and the stem's
/// statistics.
struct StemInput<'a, T> {
    image: &'a [T],
    il: Layout,
    stats: &'a NormStats,
}

/// Row ranges of `band_rows` rows (the last one shorter) covering `h` rows.
fn bands(h: usize, band_rows: usize) -> impl Iterator<Item = Range<usize>> {
    (0..h)
        .step_by(band_rows)
        .map(move |start| start..(start + band_rows).min(h))
}

/// Runs `band(x, rows, slot)` for each band of the first `h` rows of `x` (each `row` elements), the
/// bands going to the two `slots` in turn, and copies a band into its rows of `x` once the next band
/// is done: so a band may read its neighbours' rows of `x`, as far as a slot is high, before they
/// change.
fn bands_in_place<T: Copy + Send + Sync>(
    x: &mut [T],
    h: usize,
    row: usize,
    slots: &mut [&mut [T]; 2],
    mut band: impl FnMut(&[T], Range<usize>, &mut [T]),
) {
    let band_rows = slots[0].len() / row;
    let mut pending: Option<Range<usize>> = None;
    for (k, rows) in bands(h, band_rows).enumerate() {
        band(x, rows.clone(), &mut *slots[k % 2]);
        if let Some(done) = pending.replace(rows) {
            copy_rows(&*slots[(k + 1) % 2], x, done, row);
        }
    }
    if let Some(done) = pending {
        copy_rows(&*slots[(h - 1) / band_rows % 2], x, done, row);
    }
}

/// The first residual block with a stride-2 shortcut: its output is the first below half resolution.
const FIRST_DOWNSAMPLING: usize = {
    let mut i = 0;
    while ENCODER_BLOCKS[i].4 != 2 {
        i += 1;
    }
    i
};

/// Residual blocks with a stride-2 shortcut (each swaps the working buffers, see `Encoder::layers`).
const DOWNSAMPLING_BLOCKS: usize = {
    let (mut count, mut i) = (0, 0);
    while i < ENCODER_BLOCKS.len() {
        count += (ENCODER_BLOCKS[i].4 == 2) as usize;
        i += 1;
    }
    count
};

//! The whole network (the reference's `CSFlow.forward` in test mode), run on one planned arena, for any
//! precision: `Net<f32>` is the reference, `Net<f16>` stores half floats, `Net<u8>` is the int8 profile.

use super::build::{Builder, NetElement, QuantSource};
use super::corr::{self, PyramidQuant, LOOKUP_CHANNELS, LOOKUP_POINTS};
use super::cri::initial_flow;
use super::ctx::{Ctx, FEATURES};
use super::encoder::{Encoder, Norm};
use super::padding::{normalise_padded, PadMode, Padding};
use super::strip_corr::{StripCorrelation, StripScratch};
use super::update::{
    bands, hidden_q, UpdateBlock, UpdateScratch, HIDDEN, HX_CHANNELS, INP, MASK_CHANNELS,
};
use super::upsample::{convex_upsample, Crop};
use super::warm_start::{self, WarmStart};
use crate::arena::{footprint, Carver};
use crate::budget::{Budget, Governor, RunReport};
use crate::kernels::fastmath;
use crate::kernels::ops::{activate, Activation};
use crate::kernels::winograd;
use crate::kernels::{Element, Layout, Quant};
use crate::profile::Stage;
use crate::Image;
use rayon::prelude::*;

const FEATURES_POINT: &str = "fnet.conv2";
const CONTEXT_POINT: &str = "cnet.conv2";
/// The name under which the int8 section keeps the whole feature encoder in float.
pub const FLOAT_FEATURES: &str = "fnet";

/// The feature encoder in the network's own precision or, where the int8 sensitivity search keeps it
/// out of int8 (`FLOAT_FEATURES`), in f32 with only its output quantized: the flow is more sensitive to
/// its rounding than to any other layer's.
enum FeatureEncoder<T: NetElement> {
    Native(Encoder<T>),
    Float(Encoder<f32>),
}

pub struct Net<T: NetElement> {
    fnet: FeatureEncoder<T>,
    cnet: Encoder<T>,
    context_q: Quant,
    strip: StripCorrelation<T>,
    pyramid_q: PyramidQuant,
    update: UpdateBlock<T>,
}

/// Buffer sizes for padded frames up to `height × width` (multiples of 8).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Plan {
    pub height: usize,
    pub width: usize,
    /// Bytes of an encoder's half-resolution working buffer above which the encoders keep one such
    /// buffer, not two, running their half-resolution blocks in bands (`Encoder::layers`): slower
    /// (the feature encoder recomputes its convolutions for the instance norms' statistics), so
    /// only where the memory it saves is large. `BAND_ENCODERS_ABOVE` in sessions.
    pub band_encoders_above: usize,
}

/// Sessions' `Plan::band_encoders_above`: the f32 encoders of frames from about a million padded
/// pixels (1920×1080 is two) run in bands, f16's from two, int8's from four.
pub const BAND_ENCODERS_ABOVE: usize = 64 << 20;

impl Plan {
    fn grid(&self) -> (usize, usize) {
        (self.height / 8, self.width / 8)
    }

    /// Stored tensors that live for the whole frame: f1 and the pooled features.
    fn persistent(&self) -> [usize; 2] {
        let (h, w) = self.grid();
        [h * w * FEATURES, corr::features_len(h, w)]
    }

    /// The GRU's stored input `hx`, which the context encoder writes after the feature encoders.
    fn hx_len(&self) -> usize {
        let (h, w) = self.grid();
        h * w * HX_CHANNELS
    }

    /// The feature encoders' outputs: f1 and frame 2's features (level 0 of the pyramid).
    fn encoder_outputs(&self) -> [usize; 2] {
        let (h, w) = self.grid();
        [h * w * FEATURES; 2]
    }

    /// Where the encoders' scratch starts: past their outputs, over the pyramid's pooled levels,
    /// which are made from frame 2's features after the encoders.
    fn encoders_start<T: NetElement>(&self) -> usize {
        footprint::<T>(&self.encoder_outputs())
    }

    /// Where the refinement's region starts: past the persistent tensors.
    fn refinement_start<T: NetElement>(&self) -> usize {
        footprint::<T>(&self.persistent())
    }

    /// Where `hx` starts: past the reals and the refinement's scratch, which it lives beside, and
    /// past the context encoder's layers' output at the start of the encoders' scratch, which its
    /// head reads while it writes `hx` (the rest of that scratch is free by then, see
    /// `Encoder::layers`). So `hx` needs no room of its own while the encoders run.
    fn context_start<T: NetElement>(&self) -> usize {
        let head_input = footprint::<T>(&[Encoder::<T>::layers_len(self.height, self.width)]);
        (self.refinement_start::<T>() + self.refinement_words::<T>())
            .max(self.encoders_start::<T>() + head_input)
    }

    /// `hx`'s start in the encoders' scratch (see `EncoderOutput::Scratch`).
    pub(super) fn context_offset<T: NetElement>(&self) -> usize {
        self.context_start::<T>() - self.encoders_start::<T>()
    }

    /// Words of the reals and the refinement's scratch (the strip correlation's, then the update
    /// block's).
    fn refinement_words<T: NetElement>(&self) -> usize {
        footprint::<f32>(&self.reals())
            + footprint::<i32>(&[self.feature_sums::<T>()])
            + self.strip_words::<T>().max(self.update_words::<T>())
    }

    /// Reals in every profile: column strips, row strips, coords1, V0, the flow, its increment and the
    /// GRU's hidden state (the int8 profile stores a rounded copy in `hx` for the convolutions).
    fn reals(&self) -> [usize; 7] {
        let (h, w) = self.grid();
        let n = h * w;
        [n * w, n * h, 2 * n, 2 * n, 2 * n, 2 * n, n * HIDDEN]
    }

    /// The pyramid's per-vector code sums (int8 only).
    fn feature_sums<T: NetElement>(&self) -> usize {
        let (h, w) = self.grid();
        corr::sums_len::<T>(h, w)
    }

    /// The encoders' two working buffers (the image they read at the start of the second) and their
    /// band buffers.
    fn encoder_scratch<T: NetElement>(&self) -> [usize; 3] {
        let (h, w) = (self.height, self.width);
        match self.bands_encoders::<T>() {
            true => Encoder::<T>::banded_scratch_len(h, w),
            false => {
                let [buffer, bands] = Encoder::<T>::scratch_len(h, w);
                [buffer, buffer, bands]
            }
        }
    }

    /// Whether encoders in precision `T` run their half-resolution blocks in bands: where a working
    /// buffer is above `band_encoders_above` and banding saves memory (not in frames so short that
    /// the bands are most of a buffer).
    pub fn bands_encoders<T: NetElement>(&self) -> bool {
        let (h, w) = (self.height, self.width);
        let [buffer, bands] = Encoder::<T>::scratch_len(h, w);
        let banded: usize = Encoder::<T>::banded_scratch_len(h, w).iter().sum();
        buffer * std::mem::size_of::<T>() > self.band_encoders_above && banded < 2 * buffer + bands
    }

    /// The update block's whole-grid fields, then its band.
    fn update_scratch<T: NetElement>(&self) -> [usize; 4] {
        let (h, w) = self.grid();
        let [wide, flow_features, flow] = UpdateScratch::<T>::CHANNELS.map(|c| c * h * w);
        [wide, flow_features, flow, UpdateScratch::<T>::band_len(w)]
    }

    fn update_words<T: NetElement>(&self) -> usize {
        footprint::<T>(&self.update_scratch::<T>())
    }

    fn strip_words<T: NetElement>(&self) -> usize {
        let (h, w) = self.grid();
        let [features, pooled, pooled_t, pooled_q] = StripScratch::<T>::lens(h, w);
        footprint::<T>(&[features, pooled_t])
            + footprint::<f32>(&[pooled])
            + footprint::<Quant>(&[pooled_q])
    }

    /// The f32 feature encoder's output, then its scratch (see `FeatureEncoder::Float`).
    fn float_features_words(&self) -> usize {
        let (h, w) = self.grid();
        footprint::<f32>(&[h * w * FEATURES]) + footprint::<f32>(&self.encoder_scratch::<f32>())
    }

    /// Words of the transformed convolutions' scratch, at the end of the arena (see `Ctx::conv2d`):
    /// every precision has one (int8's runs on AVX2).
    pub fn kernel_scratch_words() -> usize {
        footprint::<f32>(&[winograd::SCRATCH])
    }

    /// Words (4 bytes) of the arena for precision `T`, with or without a float feature encoder. The
    /// encoders run before the pooled levels and the reals exist, so their scratch overlaps those,
    /// the refinement's scratch and `hx` (`context_start`).
    pub fn arena_words<T: NetElement>(&self, float_features: bool) -> usize {
        let refinement = self.context_start::<T>() + footprint::<T>(&[self.hx_len()]);
        let mut encoders = footprint::<T>(&self.encoder_scratch::<T>());
        if float_features {
            encoders = encoders.max(self.float_features_words());
        }
        refinement.max(self.encoders_start::<T>() + encoders) + Self::kernel_scratch_words()
    }

    /// The arena while the encoders run: their outputs f1 and frame 2's features (level 0 of the
    /// pyramid), then the encoders' scratch.
    pub(super) fn encoder_buffers<'a, T: NetElement>(
        &self,
        arena: &'a mut [f32],
    ) -> (Encodings<'a, T>, &'a mut [f32]) {
        let mut carver = Carver::new(arena);
        let [f1, features] = carver.take_array::<T, 2>(self.encoder_outputs());
        (Encodings { f1, features }, carver.rest())
    }

    /// The frame's buffers once the encoders are done with the arena (the context encoder having
    /// written `hx` in it): the persistent tensors where `encoder_buffers` put them, the pyramid's
    /// levels after frame 2's features, then the reals, the refinement's scratch and `hx`.
    pub(super) fn refinement<'a, T: NetElement>(&self, arena: &'a mut [f32]) -> Buffers<'a, T> {
        let (rest, context) = arena.split_at_mut(self.context_start::<T>());
        let hx = Carver::new(context).take::<T>(self.hx_len());
        let mut carver = Carver::new(rest);
        let [f1, features] = carver.take_array::<T, 2>(self.persistent());
        let [columns, rows, coords, v0, flow, delta, hidden] =
            carver.take_array::<f32, 7>(self.reals());
        let sums = carver.take::<i32>(self.feature_sums::<T>());
        Buffers {
            f1,
            features,
            hx,
            columns,
            rows,
            coords,
            v0,
            flow,
            delta,
            hidden,
            sums,
            scratch: carver.rest(),
        }
    }
}

/// The feature encoders' outputs: frame 1's features and frame 2's (level 0 of the pyramid, whose
/// pooled levels follow it in `Buffers::features`).
pub struct Encodings<'a, T> {
    pub f1: &'a mut [T],
    pub features: &'a mut [T],
}

/// What one frame pair asks for and where its results go.
pub struct Job<'a> {
    pub frame1: &'a Image<'a>,
    pub frame2: &'a Image<'a>,
    pub pad: PadMode,
    pub iters: usize,
    /// Full-resolution flow, interleaved (u, v), rows `flow_stride` floats apart.
    pub flow: &'a mut [f32],
    pub flow_stride: usize,
    /// Optional `h/8 × w/8 × 2` outputs on the padded grid: final low-resolution flow and CRI's V0.
    pub low: Option<&'a mut [f32]>,
    pub initial: Option<&'a mut [f32]>,
    pub budget: Budget,
}

/// Where `refine` writes: the full-resolution flow of a `height × width` frame and the optional
/// 1/8-resolution outputs (see `Job`).
pub struct Target<'a> {
    pub height: usize,
    pub width: usize,
    pub flow: &'a mut [f32],
    pub flow_stride: usize,
    pub low: Option<&'a mut [f32]>,
    pub initial: Option<&'a mut [f32]>,
}

/// A frame's buffers, carved from the arena in the same order on every frame.
pub struct Buffers<'a, T> {
    pub f1: &'a mut [T],
    pub features: &'a mut [T],
    pub hx: &'a mut [T],
    pub columns: &'a mut [f32],
    pub rows: &'a mut [f32],
    pub coords: &'a mut [f32],
    pub v0: &'a mut [f32],
    pub flow: &'a mut [f32],
    pub delta: &'a mut [f32],
    pub hidden: &'a mut [f32],
    pub sums: &'a mut [i32],
    pub scratch: &'a mut [f32],
}

impl<T: NetElement> Net<T> {
    pub fn load(b: &Builder) -> Net<T> {
        let image_q = b.fixed(-1.0, 1.0);
        let features_q = b.point(FEATURES_POINT);
        let context_q = b.point(CONTEXT_POINT);
        let fnet = if b.keeps_float(FLOAT_FEATURES) {
            let float = Builder::new(b.weights, QuantSource::Float);
            let identity = Quant::IDENTITY;
            FeatureEncoder::Float(Encoder::load(
                &float,
                "fnet",
                Norm::Instance,
                identity,
                identity,
            ))
        } else {
            FeatureEncoder::Native(Encoder::load(
                b,
                "fnet",
                Norm::Instance,
                image_q,
                features_q,
            ))
        };
        let cnet = Encoder::load(b, "cnet", Norm::Batch, image_q, context_q);
        let strip = StripCorrelation::load(b, features_q);
        let pyramid_q = PyramidQuant {
            features: features_q,
            lookup: LOOKUP_POINTS.map(|group| group.map(|name| b.point(name))),
        };
        let update = UpdateBlock::load(b, &pyramid_q, hidden_q(b), b.point(INP));
        Net {
            fnet,
            cnet,
            context_q,
            strip,
            pyramid_q,
            update,
        }
    }

    /// Whether the feature encoder runs in f32 (the arena must have room for it: `Plan::arena_words`).
    pub fn float_features(&self) -> bool {
        matches!(self.fnet, FeatureEncoder::Float(_))
    }

    /// Runs the network; the caller has validated sizes against the plan the arena was made for.
    pub fn run(&self, ctx: &Ctx, plan: &Plan, arena: &mut [f32], job: Job) -> RunReport {
        let pad = Padding::new(job.frame1.height, job.frame1.width, job.pad);
        let (e, scratch) = plan.encoder_buffers::<T>(arena);
        ctx.stage(Stage::Encoders, || {
            self.encode_features(ctx, plan, job.frame1, pad, scratch, e.f1);
            self.encode_features(ctx, plan, job.frame2, pad, scratch, e.features);
            self.encode_context(ctx, plan, job.frame1, pad, scratch);
        });
        let mut b = plan.refinement::<T>(arena);
        self.start_hidden(ctx, pad, &mut b);
        let target = Target {
            height: job.frame1.height,
            width: job.frame1.width,
            flow: job.flow,
            flow_stride: job.flow_stride,
            low: job.low,
            initial: job.initial,
        };
        let mut governor = Governor::new(job.budget, job.iters, ctx.cancelled);
        self.refine(ctx, plan, pad, &mut b, None, &mut governor, target)
    }

    /// The stored context layout: `[h | inp | motion | flow]` per cell of the 1/8 grid.
    pub(super) fn hx_layout(pad: Padding) -> Layout {
        Layout::dense(pad.height / 8, pad.width / 8, HX_CHANNELS)
    }

    /// Normalises and pads `frame` into the scratch image, then runs the feature encoder into
    /// `features` (the dense 1/8 grid).
    pub(super) fn encode_features(
        &self,
        ctx: &Ctx,
        plan: &Plan,
        frame: &Image,
        pad: Padding,
        scratch: &mut [f32],
        features: &mut [T],
    ) {
        let grid =
            Layout::dense(pad.height / 8, pad.width / 8, FEATURES).with_q(self.pyramid_q.features);
        match &self.fnet {
            FeatureEncoder::Native(fnet) => {
                let out = EncoderOutput::Buffer(features);
                run_encoder(fnet, ctx, plan, frame, pad, scratch, out, grid);
            }
            FeatureEncoder::Float(fnet) => {
                let mut carver = Carver::new(&mut *scratch);
                let real = carver.take::<f32>(grid.span());
                // Its layers are not quantization points: an int8 report shows only its output.
                let quiet = Ctx {
                    observer: None,
                    ..*ctx
                };
                let rl = grid.with_q(Quant::IDENTITY);
                let out = EncoderOutput::Buffer(&mut *real);
                run_encoder(fnet, &quiet, plan, frame, pad, carver.rest(), out, rl);
                quantize_features(real, features, grid);
                ctx.observe(FEATURES_POINT, features, grid);
            }
        }
    }

    /// Normalises and pads `frame` into the scratch image, then runs the context encoder into the
    /// first channels of `hx`, which lies in `scratch` (`Plan::context_offset`): the last encoder
    /// to run, since the others' scratch covers `hx`.
    pub(super) fn encode_context(
        &self,
        ctx: &Ctx,
        plan: &Plan,
        frame: &Image,
        pad: Padding,
        scratch: &mut [f32],
    ) {
        let out = EncoderOutput::Scratch(plan.context_offset::<T>());
        let l = Self::hx_layout(pad).channels(0, 2 * HIDDEN);
        run_encoder(&self.cnet, ctx, plan, frame, pad, scratch, out, l);
    }

    /// The GRU's initial state and input from the context in `hx`: `h = tanh`, `inp = relu`.
    pub(super) fn start_hidden(&self, ctx: &Ctx, pad: Padding, b: &mut Buffers<T>) {
        let hxl = Self::hx_layout(pad);
        let uq = self.update.q;
        init_hidden(
            b.hx,
            hxl.channels(0, HIDDEN).with_q(self.context_q),
            b.hidden,
            uq.hidden,
        );
        let inp = hxl.channels(HIDDEN, HIDDEN);
        activate(
            ctx.isa,
            b.hx,
            inp.with_q(self.context_q),
            Activation::Relu,
            uq.inp,
        );
        ctx.observe(INP, b.hx, inp.with_q(uq.inp));
    }

    /// From the encoded pair in `b` (`f1`, `features`, the GRU state) to the flow: strip correlation,
    /// V0, the pyramid, the refinement iterations the governor allows, the mask and the upsampling.
    /// `warm` is a 1/8-resolution flow the iterations start from (see `WarmStart`).
    #[allow(clippy::too_many_arguments)]
    pub(super) fn refine(
        &self,
        ctx: &Ctx,
        plan: &Plan,
        pad: Padding,
        b: &mut Buffers<T>,
        warm: Option<(&[f32], WarmStart)>,
        governor: &mut Governor,
        out: Target,
    ) -> RunReport {
        let (h, w) = (pad.height / 8, pad.width / 8);
        let n = h * w;
        let grid = Layout::dense(h, w, FEATURES).with_q(self.pyramid_q.features);
        let [fl, pl, ptl, pql] = StripScratch::<T>::lens(h, w);
        let mut carver = Carver::new(&mut *b.scratch);
        let strip_scratch = StripScratch {
            features: carver.take(fl),
            pooled: carver.take(pl),
            pooled_t: carver.take(ptl),
            pooled_q: carver.take(pql),
        };
        ctx.stage(Stage::StripCorrelation, || {
            self.strip.run(
                ctx,
                b.f1,
                b.features,
                grid,
                strip_scratch,
                &mut b.columns[..n * w],
                &mut b.rows[..n * h],
            );
            initial_flow(b.columns, b.rows, h, w, b.v0);
        });
        let pq = self.pyramid_q;
        let pyramid = ctx.stage(Stage::Pyramid, || {
            corr::build(h, w, b.features, b.columns, b.rows, b.sums, pq)
        });

        let coords = &mut b.coords[..2 * n];
        match warm {
            None => offset_grid(coords, w, b.v0),
            Some((previous, mode)) => warm_start::start(coords, w, previous, b.v0, mode),
        }
        let [wide, flow_features, flow_in, band] =
            Carver::new(&mut *b.scratch).take_array::<T, 4>(plan.update_scratch::<T>());
        let mut s = UpdateScratch {
            wide,
            flow_features,
            flow: flow_in,
            band,
        };
        let uq = self.update.q;
        let flow_l = Layout::dense(h, w, UpdateScratch::<T>::CHANNELS[2]).with_q(uq.flow);
        let (flow, delta) = (&mut *b.flow, &mut *b.delta);
        let stop = loop {
            if let Some(stop) = governor.before() {
                break stop;
            }
            for rows in bands(h) {
                let (first, pixels) = (rows.start == 0, rows.start * w..rows.end * w);
                ctx.stage_band(Stage::Lookup, first, || {
                    ctx.count_macs(pixels.len() * corr::LOOKUP_MACS_PER_PIXEL);
                    pyramid.lookup(ctx.isa, b.f1, coords, pixels, s.band)
                });
                let band_l = Layout::dense(rows.len(), w, LOOKUP_CHANNELS);
                for (l, names) in LOOKUP_POINTS.iter().enumerate() {
                    for (ch, name) in names.iter().enumerate() {
                        let group = corr::lookup_group(band_l, l, ch).with_q(pq.lookup[l][ch]);
                        ctx.observe_band(name, s.band, group, first);
                    }
                }
                // The update block's call is counted below.
                ctx.stage_band(Stage::Update, false, || {
                    self.update.correlation_features(ctx, w, rows, &mut s)
                });
            }
            ctx.stage(Stage::Update, || {
                flow_from_coords(coords, w, flow);
                encode_flow(flow, s.flow, flow_l);
                self.update
                    .step(ctx, (h, w), b.hidden, b.hx, &mut s, flow, delta);
                coords
                    .par_iter_mut()
                    .zip(&delta[..2 * n])
                    .for_each(|(c, d)| *c += d);
            });
            if let Some(stop) = governor.after(&delta[..2 * n]) {
                break stop;
            }
        };
        ctx.stage(Stage::Upsampling, || {
            self.update.mask_hidden(ctx, (h, w), b.hx, &mut s);
            flow_from_coords(coords, w, flow);
            let crop = Crop {
                top: pad.top,
                left: pad.left,
                height: out.height,
                width: out.width,
            };
            for rows in bands(h) {
                self.update.mask(ctx, (h, w), rows.clone(), &mut s);
                let mask = &s.band[..rows.len() * w * MASK_CHANNELS];
                let (mask_q, stride) = (self.update.mask_q(), out.flow_stride);
                convex_upsample(flow, mask, mask_q, (h, w), rows, crop, out.flow, stride);
            }
        });
        if let Some(low) = out.low {
            low[..2 * n].copy_from_slice(&flow[..2 * n]);
        }
        if let Some(initial) = out.initial {
            initial[..2 * n].copy_from_slice(&b.v0[..2 * n]);
        }
        governor.report(stop)
    }
}

/// Where an encoder's head writes.
enum EncoderOutput<'a, U> {
    /// A buffer of its own.
    Buffer(&'a mut [U]),
    /// The encoder's scratch from this word on, past the layers' output.
    Scratch(usize),
}

/// Normalises and pads `frame` (quantized as `encoder` reads it) into the encoder's second working
/// buffer in `scratch`, or into its own output buffer where its blocks in bands read the image apart
/// (`Encoder::reads_image_apart`), and runs `encoder` on it into `out` (`ol`).
#[allow(clippy::too_many_arguments)]
fn run_encoder<U: NetElement>(
    encoder: &Encoder<U>,
    ctx: &Ctx,
    plan: &Plan,
    frame: &Image,
    pad: Padding,
    scratch: &mut [f32],
    mut out: EncoderOutput<U>,
    ol: Layout,
) {
    let banded = plan.bands_encoders::<U>();
    let [first, second, bands] = plan.encoder_scratch::<U>();
    let il =
        Layout::dense(pad.height, pad.width, Encoder::<U>::IMAGE_CHANNELS).with_q(encoder.input_q);
    let xl = {
        let (x, others) = scratch.split_at_mut(footprint::<U>(&[first]));
        let x = Carver::new(x).take::<U>(first);
        let [t, bands] = Carver::new(others).take_array::<U, 2>([second, bands]);
        match &mut out {
            EncoderOutput::Buffer(image) if encoder.reads_image_apart(banded) => {
                normalise_padded(frame, &ctx.yuv, pad, image, il);
                encoder.layers(ctx, Some(&image[..il.span()]), il, [x, t, bands], banded)
            }
            _ => {
                normalise_padded(frame, &ctx.yuv, pad, t, il);
                encoder.layers(ctx, None, il, [x, t, bands], banded)
            }
        }
    };
    // The layers' output is at the start of the scratch.
    let (x, out) = match out {
        EncoderOutput::Buffer(out) => (scratch, out),
        EncoderOutput::Scratch(offset) => {
            let (x, rest) = scratch.split_at_mut(offset);
            (x, Carver::new(rest).take::<U>(ol.span()))
        }
    };
    encoder.head(ctx, Carver::new(x).take::<U>(xl.span()), xl, out, ol);
}

/// The float feature encoder's dense output in the network's stored features (`l`).
fn quantize_features<T: Element>(real: &[f32], features: &mut [T], l: Layout) {
    features[..l.span()]
        .par_iter_mut()
        .zip(&real[..l.span()])
        .for_each(|(v, &r)| *v = T::encode(r, l.q));
}

/// `coords[p] = grid(p) + offset[p]`: the coordinate grid (x = column, y = row) plus a flow.
fn offset_grid(coords: &mut [f32], w: usize, offset: &[f32]) {
    coords
        .par_chunks_mut(2)
        .zip(offset.par_chunks(2))
        .enumerate()
        .for_each(|(p, (c, o))| {
            c[0] = (p % w) as f32 + o[0];
            c[1] = (p / w) as f32 + o[1];
        });
}

/// `flow = coords1 − coords0`.
fn flow_from_coords(coords: &[f32], w: usize, flow: &mut [f32]) {
    flow[..coords.len()]
        .par_chunks_mut(2)
        .zip(coords.par_chunks(2))
        .enumerate()
        .for_each(|(p, (f, c))| {
            f[0] = c[0] - (p % w) as f32;
            f[1] = c[1] - (p / w) as f32;
        });
}

/// `hidden = tanh(context)` in f32, and its stored copy (quantized by `to`) in place of the context.
fn init_hidden<T: Element>(hx: &mut [T], l: Layout, hidden: &mut [f32], to: Quant) {
    hidden[..l.pixels() * HIDDEN]
        .par_chunks_mut(HIDDEN)
        .zip(hx[..l.span()].par_chunks_mut(l.stride))
        .for_each(|(state, px)| {
            for (h, v) in state.iter_mut().zip(&mut px[l.offset..l.offset + HIDDEN]) {
                *h = fastmath::tanh(v.decode(l.q));
                *v = T::encode(*h, to);
            }
        });
}

/// The flow as the motion encoder's input (`l`: its stored channels; padding channels hold zero).
fn encode_flow<T: Element>(flow: &[f32], out: &mut [T], l: Layout) {
    out[..l.span()]
        .par_chunks_mut(l.stride)
        .zip(flow.par_chunks(2))
        .for_each(|(px, f)| {
            for (k, v) in px.iter_mut().enumerate() {
                *v = T::encode(f.get(k).copied().unwrap_or(0.0), l.q);
            }
        });
}

#[cfg(all(test, feature = "bundled-model"))]
mod tests {
    use super::*;
    use crate::kernels::IsaToken;
    use crate::{Model, NetRef, PixelFormat, Precision};
    use std::sync::Mutex;

    /// The encoders with their half-resolution blocks in bands compute exactly what they compute
    /// with whole tensors, in every precision and on every ISA: 520 × 30 pads to 520 × 32, whose 260
    /// half-resolution rows make four whole bands and a short one, and 130 quarter-resolution rows 17
    /// shortcut bands, the last short (a frame tall enough for bands to save memory).
    #[test]
    fn banded_encoders_match_whole_tensors_exactly() {
        let (h, w) = (520, 30);
        let rgb: Vec<u8> = (0..h * w * 3).map(|i| (i * 7919 % 251) as u8).collect();
        let frame = Image::packed(&rgb, w, h, PixelFormat::Rgb8).unwrap();
        let model = Model::bundled().unwrap();
        for precision in [Precision::F32, Precision::F16, Precision::Int8] {
            match model.net(precision).unwrap() {
                NetRef::F32(net) => same_in_bands(net, &frame),
                NetRef::F16(net) => same_in_bands(net, &frame),
                NetRef::Int8(net) => same_in_bands(net, &frame),
            }
        }
    }

    fn same_in_bands<T: NetElement>(net: &Net<T>, frame: &Image) {
        let whole = Plan {
            height: 520,
            width: 32,
            band_encoders_above: usize::MAX,
        };
        let banded = Plan {
            band_encoders_above: 0,
            ..whole
        };
        assert!(banded.bands_encoders::<T>() && !whole.bands_encoders::<T>());
        for isa in IsaToken::available() {
            let [a, b] = [whole, banded].map(|plan| encodings(net, &plan, isa, frame));
            assert!(a == b, "{isa}, {}", std::any::type_name::<T>());
        }
    }

    /// Both frames' features and the context (the channels of `hx` the context encoder writes), as
    /// bit patterns.
    fn encodings<T: NetElement>(
        net: &Net<T>,
        plan: &Plan,
        isa: IsaToken,
        frame: &Image,
    ) -> Vec<u32> {
        let mut arena = vec![0f32; plan.arena_words::<T>(net.float_features())];
        let mut words = vec![0f32; winograd::SCRATCH];
        let kernel_scratch = Mutex::new(words.as_mut_slice());
        let ctx = Ctx::plain(isa, &kernel_scratch);
        let pad = Padding::new(frame.height, frame.width, PadMode::Sintel);
        let (e, scratch) = plan.encoder_buffers::<T>(&mut arena);
        net.encode_features(&ctx, plan, frame, pad, scratch, e.f1);
        net.encode_features(&ctx, plan, frame, pad, scratch, e.features);
        net.encode_context(&ctx, plan, frame, pad, scratch);
        let bits = |v: &T| v.decode(Quant::IDENTITY).to_bits();
        let mut all: Vec<u32> = e.f1.iter().chain(&*e.features).map(bits).collect();
        let hx = &mut scratch[plan.context_offset::<T>()..];
        let hx = Carver::new(hx).take::<T>(plan.hx_len());
        let context = hx.chunks(HX_CHANNELS).flat_map(|px| &px[..2 * HIDDEN]);
        all.extend(context.map(bits));
        all
    }
}

//! The whole network (the reference's `CSFlow.forward` in test mode), run on one planned arena.

use super::corr;
use super::cri::initial_flow;
use super::encoder::{Encoder, Norm};
use super::padding::{normalise_padded, PadMode, Padding};
use super::strip_corr::{StripCorrelation, StripScratch};
use super::update::{UpdateBlock, UpdateScratch, HIDDEN, HX_CHANNELS, MASK_CHANNELS};
use super::upsample::{convex_upsample, Crop};
use crate::arena::{footprint, Carver};
use crate::kernels::ops::{activate, Activation};
use crate::kernels::{Isa, Layout};
use crate::weights::WeightFile;
use crate::Image;
use rayon::prelude::*;

const FEATURES: usize = 256;

pub struct Net {
    fnet: Encoder,
    cnet: Encoder,
    strip: StripCorrelation,
    update: UpdateBlock,
}

/// Buffer sizes for padded frames up to `height × width` (multiples of 8).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Plan {
    pub height: usize,
    pub width: usize,
}

impl Plan {
    fn grid(&self) -> (usize, usize) {
        (self.height / 8, self.width / 8)
    }

    /// f1, pooled features, column strips, row strips, hx, coords1, V0.
    fn persistent(&self) -> [usize; 7] {
        let (h, w) = self.grid();
        let n = h * w;
        let [features, columns, rows] = corr::pyramid_lens(h, w);
        [
            n * FEATURES,
            features,
            columns,
            rows,
            n * HX_CHANNELS,
            2 * n,
            2 * n,
        ]
    }

    /// Image, then the encoders' three working buffers.
    fn encoder_scratch(&self) -> [usize; 4] {
        let e = Encoder::scratch_len(self.height, self.width);
        [self.height * self.width * 3, e, e, e]
    }

    fn update_scratch(&self) -> [usize; 7] {
        let (h, w) = self.grid();
        UpdateScratch::CHANNELS.map(|c| c * h * w)
    }

    fn strip_scratch(&self) -> [usize; 5] {
        let (h, w) = self.grid();
        StripScratch::lens(h, w)
    }

    /// Elements of the arena.
    pub fn arena_len(&self) -> usize {
        let scratch = footprint(&self.encoder_scratch())
            .max(footprint(&self.strip_scratch()))
            .max(footprint(&self.update_scratch()));
        footprint(&self.persistent()) + scratch
    }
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
}

impl Net {
    pub fn load(w: &WeightFile) -> Net {
        Net {
            fnet: Encoder::load(w, "fnet", Norm::Instance),
            cnet: Encoder::load(w, "cnet", Norm::Batch),
            strip: StripCorrelation::load(w),
            update: UpdateBlock::load(w),
        }
    }

    /// Runs the network; the caller has validated sizes against the plan the arena was made for.
    pub fn run(&self, isa: Isa, plan: &Plan, arena: &mut [f32], job: Job) {
        let (height, width) = (job.frame1.height, job.frame1.width);
        let pad = Padding::new(height, width, job.pad);
        let (h, w) = (pad.height / 8, pad.width / 8);
        let n = h * w;
        let grid = Layout::dense(h, w, FEATURES);
        let mut carver = Carver::new(arena);
        let [f1, features, columns, rows, hx, coords, v0] = carver.take_array(plan.persistent());
        let scratch = carver.rest();

        let [image, a, b, c] = Carver::new(scratch).take_array(plan.encoder_scratch());
        let il = Layout::dense(pad.height, pad.width, 3);
        normalise_padded(job.frame1, pad, image);
        self.fnet
            .run(isa, image, il, [&mut *a, &mut *b, &mut *c], f1, grid);
        let hxl = Layout::dense(h, w, HX_CHANNELS);
        self.cnet.run(
            isa,
            image,
            il,
            [&mut *a, &mut *b, &mut *c],
            hx,
            hxl.channels(0, 2 * HIDDEN),
        );
        activate(hx, hxl.channels(0, HIDDEN), Activation::Tanh);
        activate(hx, hxl.channels(HIDDEN, HIDDEN), Activation::Relu);
        normalise_padded(job.frame2, pad, image);
        self.fnet.run(isa, image, il, [a, b, c], features, grid);

        let [queries, keys, pooled, packed, zero_bias] =
            Carver::new(scratch).take_array(plan.strip_scratch());
        let strip_scratch = StripScratch {
            queries,
            keys,
            pooled,
            packed,
            zero_bias,
        };
        self.strip.run(
            isa,
            f1,
            features,
            grid,
            strip_scratch,
            &mut columns[..n * w],
            &mut rows[..n * h],
        );
        initial_flow(columns, rows, h, w, v0);
        let pyramid = corr::build(h, w, features, columns, rows);

        let coords = &mut coords[..2 * n];
        offset_grid(coords, w, v0);
        let [corr_buf, wide, motion_in, flow_features, flow, rhx, delta] =
            Carver::new(scratch).take_array(plan.update_scratch());
        let mut s = UpdateScratch {
            corr: corr_buf,
            wide,
            motion_in,
            flow_features,
            flow,
            rhx,
            delta,
        };
        for iter in 0..job.iters {
            pyramid.lookup(isa, f1, coords, s.corr);
            flow_from_coords(coords, w, s.flow);
            self.update
                .step(isa, (h, w), hx, &mut s, iter + 1 == job.iters);
            coords
                .par_iter_mut()
                .zip(&s.delta[..2 * n])
                .for_each(|(c, d)| *c += d);
        }
        flow_from_coords(coords, w, s.flow);
        let crop = Crop {
            top: pad.top,
            left: pad.left,
            height,
            width,
        };
        convex_upsample(
            s.flow,
            &s.corr[..n * MASK_CHANNELS],
            (h, w),
            crop,
            job.flow,
            job.flow_stride,
        );
        if let Some(low) = job.low {
            low[..2 * n].copy_from_slice(&s.flow[..2 * n]);
        }
        if let Some(initial) = job.initial {
            initial[..2 * n].copy_from_slice(&v0[..2 * n]);
        }
    }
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

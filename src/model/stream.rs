//! A video stream through the network. Frame k's feature and context encodings are computed once,
//! when it arrives, and kept: the pair (k−1, k) takes frame k−1's from the stream's buffers, so a
//! streamed pair runs one feature-encoder pass fewer than a pair and computes exactly what
//! `Net::run(k−1, k)` computes. With both frames encoded, the backward pair (k, k−1) needs no encoder
//! at all: its features are the same two tensors swapped, its context is frame k's.

use super::build::NetElement;
use super::consistency::{self, Consistency, PlaneMut};
use super::csflow::{Net, Plan, Target};
use super::ctx::{Ctx, FEATURES};
use super::padding::{PadMode, Padding};
use super::update::HIDDEN;
use super::warm_start::{self, WarmStart};
use crate::arena::{footprint, Carver};
use crate::budget::{Budget, Governor, RunReport};
use crate::kernels::Layout;
use crate::Image;
use rayon::prelude::*;

/// Channels of the context encoder's output (GRU state and input).
const CONTEXT: usize = 2 * HIDDEN;

/// The stream's buffers, after the network's, for frames up to `plan` (padded) and `max_height ×
/// max_width` (the backward flow, when the stream is bidirectional).
#[derive(Clone, Copy, Debug)]
pub struct StreamPlan {
    pub plan: Plan,
    pub max_height: usize,
    pub max_width: usize,
    pub bidirectional: bool,
}

/// Kept encodings (the precision's element type), then reals: the previous pair's 1/8 flow, its
/// projection, the projection's weights and the full-resolution backward flow.
struct StreamBuffers<'a, T> {
    features: &'a mut [T],
    context: &'a mut [T],
    previous_low: &'a mut [f32],
    warm: &'a mut [f32],
    weights: &'a mut [f32],
    backward: &'a mut [f32],
}

impl StreamPlan {
    fn lens(&self) -> ([usize; 2], [usize; 4]) {
        let n = (self.plan.height / 8) * (self.plan.width / 8);
        let backward = if self.bidirectional {
            2 * self.max_height * self.max_width
        } else {
            0
        };
        ([n * FEATURES, n * CONTEXT], [2 * n, 2 * n, n, backward])
    }

    /// Words of arena the stream needs beyond the network's.
    pub fn words<T: NetElement>(&self) -> usize {
        let (kept, reals) = self.lens();
        footprint::<T>(&kept) + footprint::<f32>(&reals)
    }

    fn carve<'a, T: NetElement>(&self, extra: &'a mut [f32]) -> StreamBuffers<'a, T> {
        let (kept, reals) = self.lens();
        let mut carver = Carver::new(extra);
        let [features, context] = carver.take_array::<T, 2>(kept);
        let [previous_low, warm, weights, backward] = carver.take_array::<f32, 4>(reals);
        StreamBuffers {
            features,
            context,
            previous_low,
            warm,
            weights,
            backward,
        }
    }
}

/// One frame pushed into a stream.
pub struct PushJob<'a> {
    pub frame: &'a Image<'a>,
    pub pad: PadMode,
    pub iters: usize,
    pub budget: Budget,
    /// The stream's buffers hold the previous frame's encodings (and its pair's flow if `warm` is
    /// not `Off`); without it this frame only fills them.
    pub has_previous: bool,
    pub warm: WarmStart,
    pub out: PairTarget<'a>,
}

/// Where a streamed pair's results go.
pub struct PairTarget<'a> {
    pub forward: Target<'a>,
    /// Also compute the backward flow (needs a bidirectional plan); into `backward` if given, and
    /// the consistency of the two into `validity` if given.
    pub bidirectional: bool,
    pub backward: Option<PlaneMut<'a, f32>>,
    pub validity: Option<PlaneMut<'a, u8>>,
    pub consistency: Consistency,
}

/// What a streamed pair's refinements did.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub struct PairReport {
    pub forward: RunReport,
    pub backward: Option<RunReport>,
}

impl<T: NetElement> Net<T> {
    /// Encodes `job.frame`, keeps its encodings, and, if the stream has a previous frame, computes
    /// the pair's flow (and the backward flow and its consistency when asked).
    pub fn push(
        &self,
        ctx: &Ctx,
        sp: &StreamPlan,
        arena: &mut [f32],
        extra: &mut [f32],
        job: PushJob,
    ) -> Option<PairReport> {
        let (height, width) = (job.frame.height, job.frame.width);
        let pad = Padding::new(height, width, job.pad);
        let plan = &sp.plan;
        let (h, w) = (pad.height / 8, pad.width / 8);
        let n = h * w;
        let (e, scratch) = plan.encoder_buffers::<T>(arena);
        let m = sp.carve::<T>(extra);
        let hxl = Self::hx_layout(pad).channels(0, CONTEXT);
        self.encode_features(ctx, plan, job.frame, pad, scratch, e.features);
        self.encode_context(ctx, plan, job.frame, pad, scratch);
        let mut b = plan.refinement::<T>(arena);
        let len = n * FEATURES;
        if job.has_previous {
            b.f1[..len].copy_from_slice(&m.features[..len]);
        }
        m.features[..len].copy_from_slice(&b.features[..len]);
        // This frame's context is kept for the next pair; this pair's is the previous frame's.
        swap_channels(&mut m.context[..n * CONTEXT], b.hx, hxl);
        if !job.has_previous {
            return None;
        }
        self.start_hidden(ctx, pad, &mut b);
        let warm = match job.warm {
            WarmStart::Off => None,
            mode => {
                warm_start::forward_project(m.previous_low, h, w, m.warm, m.weights);
                Some((&*m.warm, mode))
            }
        };
        let out = job.out;
        let forward = out.forward;
        let mut governor = Governor::new(job.budget, job.iters, ctx.cancelled);
        let forward_target = Target {
            height,
            width,
            flow: &mut *forward.flow,
            flow_stride: forward.flow_stride,
            low: forward.low,
            initial: forward.initial,
        };
        let forward_report =
            self.refine(ctx, plan, pad, &mut b, warm, &mut governor, forward_target);
        m.previous_low[..2 * n].copy_from_slice(&b.flow[..2 * n]);
        if !out.bidirectional {
            return Some(PairReport {
                forward: forward_report,
                backward: None,
            });
        }

        b.f1[..len]
            .par_chunks_mut(FEATURES)
            .zip(b.features[..len].par_chunks_mut(FEATURES))
            .for_each(|(a, c)| a.swap_with_slice(c));
        copy_channels(&m.context[..n * CONTEXT], b.hx, hxl);
        self.start_hidden(ctx, pad, &mut b);
        let backward = match out.backward {
            Some(plane) => plane,
            None => PlaneMut {
                data: m.backward,
                stride: 2 * width,
            },
        };
        let mut governor = Governor::new(job.budget, job.iters, ctx.cancelled);
        let backward_target = Target {
            height,
            width,
            flow: &mut *backward.data,
            flow_stride: backward.stride,
            low: None,
            initial: None,
        };
        let backward_report =
            self.refine(ctx, plan, pad, &mut b, None, &mut governor, backward_target);
        if let Some(validity) = out.validity {
            consistency::validity(
                forward.flow,
                forward.flow_stride,
                backward.data,
                backward.stride,
                (height, width),
                out.consistency,
                validity.data,
                validity.stride,
            );
        }
        Some(PairReport {
            forward: forward_report,
            backward: Some(backward_report),
        })
    }
}

/// Exchanges a dense tensor with the channel range `l` of a wider buffer.
fn swap_channels<T: Send>(dense: &mut [T], wide: &mut [T], l: Layout) {
    wide[..l.span()]
        .par_chunks_mut(l.stride)
        .zip(dense.par_chunks_mut(l.c))
        .for_each(|(w, d)| w[l.offset..l.offset + l.c].swap_with_slice(d));
}

/// Copies a dense tensor into the channel range `l` of a wider buffer.
fn copy_channels<T: Copy + Send + Sync>(src: &[T], dst: &mut [T], l: Layout) {
    dst[..l.span()]
        .par_chunks_mut(l.stride)
        .zip(src.par_chunks(l.c))
        .for_each(|(d, s)| d[l.offset..l.offset + l.c].copy_from_slice(s));
}

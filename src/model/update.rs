//! The update block (`BasicUpdateBlock`): motion encoder, separable ConvGRU, flow head and mask head.
//!
//! Channel plan of the GRU's input buffer `hx` (384 channels per pixel), so that every concatenation of
//! the reference is a view: `[h (128) | inp (128) | motion features (126) | flow (2)]`. `x` = channels
//! 128..384 is the GRU input `[inp, motion]`; `rhx` holds `[r⊙h | x]` for the candidate convolution.

use super::encoder::load_conv;
use crate::kernels::ops::{activate, copy, for_each_pixel, Activation};
use crate::kernels::{conv2d, ConvShape, Isa, Layout, PackedConv};
use crate::weights::WeightFile;

pub const HIDDEN: usize = 128;
pub const HX_CHANNELS: usize = 384;
pub const MASK_CHANNELS: usize = 576;
const _: () = assert!(
    MASK_CHANNELS <= super::corr::LOOKUP_CHANNELS,
    "the mask reuses the lookup buffer"
);
const MOTION: usize = 126;

struct GruPass {
    /// `convz` and `convr` as one convolution (256 outputs: z then r).
    zr: PackedConv,
    q: PackedConv,
}

pub struct UpdateBlock {
    convc1: PackedConv,
    convc2: PackedConv,
    convf1: PackedConv,
    convf2: PackedConv,
    conv: PackedConv,
    gru: [GruPass; 2],
    flow_head1: PackedConv,
    flow_head2: PackedConv,
    mask1: PackedConv,
    /// `mask.2` with the reference's 0.25 folded in (exact: a power of two).
    mask2: PackedConv,
}

/// Arena scratch of one iteration (`h·w` pixels each; channel counts in `UpdateScratch::CHANNELS`).
pub struct UpdateScratch<'a> {
    pub corr: &'a mut [f32],
    pub wide: &'a mut [f32],
    pub motion_in: &'a mut [f32],
    pub flow_features: &'a mut [f32],
    pub flow: &'a mut [f32],
    pub rhx: &'a mut [f32],
    pub delta: &'a mut [f32],
}

impl UpdateScratch<'_> {
    /// Per-pixel channels of the fields, in order. `corr` also holds the mask (576 ≤ 648) and `wide`
    /// every 256-channel intermediate (convc1, z|r, flow-head and mask-head hidden layers).
    pub const CHANNELS: [usize; 7] = [
        super::corr::LOOKUP_CHANNELS,
        256,
        256,
        128,
        2,
        HX_CHANNELS,
        2,
    ];
}

fn scaled(mut conv: PackedConv, factor: f32) -> PackedConv {
    conv.scale(factor);
    conv
}

impl UpdateBlock {
    pub fn load(w: &WeightFile) -> UpdateBlock {
        let conv = |name: &str, cout, cin, kh, kw| {
            load_conv(
                w,
                &format!("update_block.{name}"),
                ConvShape::new(cout, cin, kh, kw, 1, kh / 2, kw / 2),
                true,
                None,
            )
        };
        let gru = |suffix: &str, kh, kw| GruPass {
            zr: PackedConv::concat_outputs(
                &conv(&format!("gru.convz{suffix}"), 128, 384, kh, kw),
                &conv(&format!("gru.convr{suffix}"), 128, 384, kh, kw),
            ),
            q: conv(&format!("gru.convq{suffix}"), 128, 384, kh, kw),
        };
        UpdateBlock {
            convc1: conv("encoder.convc1", 256, 648, 1, 1),
            convc2: conv("encoder.convc2", 192, 256, 3, 3),
            convf1: conv("encoder.convf1", 128, 2, 7, 7),
            convf2: conv("encoder.convf2", 64, 128, 3, 3),
            conv: conv("encoder.conv", MOTION, 256, 3, 3),
            gru: [gru("1", 1, 5), gru("2", 5, 1)],
            flow_head1: conv("flow_head.conv1", 256, 128, 3, 3),
            flow_head2: conv("flow_head.conv2", 2, 256, 3, 3),
            mask1: conv("mask.0", 256, 128, 3, 3),
            mask2: scaled(conv("mask.2", 576, 256, 1, 1), 0.25),
        }
    }

    /// One refinement step. `corr` holds this iteration's lookup and `flow` the current flow
    /// (`coords1 − coords0`); updates the hidden state in `hx` and writes the flow increment to
    /// `s.delta`, and, when `mask` is set, the upsampling mask to `s.corr`.
    pub fn step(
        &self,
        isa: Isa,
        grid: (usize, usize),
        hx: &mut [f32],
        s: &mut UpdateScratch,
        mask: bool,
    ) {
        let (h, w) = grid;
        let dense = |c| Layout::dense(h, w, c);
        let hxl = dense(HX_CHANNELS);
        // Motion encoder: [relu(convc2(relu(convc1(corr)))) (192), relu(convf2(relu(convf1(flow)))) (64)].
        conv2d(
            isa,
            self.convc1.weights(),
            s.corr,
            dense(648),
            s.wide,
            dense(256),
            true,
        );
        conv2d(
            isa,
            self.convc2.weights(),
            s.wide,
            dense(256),
            s.motion_in,
            dense(256).channels(0, 192),
            true,
        );
        conv2d(
            isa,
            self.convf1.weights(),
            s.flow,
            dense(2),
            s.flow_features,
            dense(128),
            true,
        );
        conv2d(
            isa,
            self.convf2.weights(),
            s.flow_features,
            dense(128),
            s.motion_in,
            dense(256).channels(192, 64),
            true,
        );
        conv2d(
            isa,
            self.conv.weights(),
            s.motion_in,
            dense(256),
            hx,
            hxl.channels(2 * HIDDEN, MOTION),
            true,
        );
        copy(s.flow, dense(2), hx, hxl.channels(2 * HIDDEN + MOTION, 2));
        copy(
            hx,
            hxl.channels(HIDDEN, 256),
            s.rhx,
            hxl.channels(HIDDEN, 256),
        );
        for pass in &self.gru {
            self.gru_pass(isa, pass, grid, hx, s);
        }
        let hl = hxl.channels(0, HIDDEN);
        conv2d(
            isa,
            self.flow_head1.weights(),
            hx,
            hl,
            s.wide,
            dense(256),
            true,
        );
        conv2d(
            isa,
            self.flow_head2.weights(),
            s.wide,
            dense(256),
            s.delta,
            dense(2),
            false,
        );
        if mask {
            conv2d(isa, self.mask1.weights(), hx, hl, s.wide, dense(256), true);
            conv2d(
                isa,
                self.mask2.weights(),
                s.wide,
                dense(256),
                s.corr,
                dense(MASK_CHANNELS),
                false,
            );
        }
    }

    /// `z = σ(convz[h, x])`, `r = σ(convr[h, x])`, `q = tanh(convq[r⊙h, x])`, `h ← (1 − z)⊙h + z⊙q`.
    fn gru_pass(
        &self,
        isa: Isa,
        pass: &GruPass,
        grid: (usize, usize),
        hx: &mut [f32],
        s: &mut UpdateScratch,
    ) {
        let (h, w) = grid;
        let hxl = Layout::dense(h, w, HX_CHANNELS);
        let zrl = Layout::dense(h, w, 2 * HIDDEN);
        conv2d(isa, pass.zr.weights(), hx, hxl, s.wide, zrl, false);
        activate(s.wide, zrl, Activation::Sigmoid);
        let (state, gates): (&[f32], &[f32]) = (hx, s.wide);
        for_each_pixel(s.rhx, hxl.channels(0, HIDDEN), |p, out| {
            let hp = &state[p * HX_CHANNELS..p * HX_CHANNELS + HIDDEN];
            let r = &gates[p * 2 * HIDDEN + HIDDEN..(p + 1) * 2 * HIDDEN];
            for k in 0..HIDDEN {
                out[k] = r[k] * hp[k];
            }
        });
        let ql = Layout::dense(h, w, HIDDEN);
        let (candidate, _) = s.corr.split_at_mut(ql.span());
        conv2d(isa, pass.q.weights(), s.rhx, hxl, candidate, ql, false);
        let wide: &[f32] = s.wide;
        let candidate: &[f32] = candidate;
        for_each_pixel(hx, hxl.channels(0, HIDDEN), |p, state| {
            let z = &wide[p * 2 * HIDDEN..p * 2 * HIDDEN + HIDDEN];
            let q = &candidate[p * HIDDEN..(p + 1) * HIDDEN];
            for k in 0..HIDDEN {
                state[k] = (1.0 - z[k]) * state[k] + z[k] * q[k].tanh();
            }
        });
    }
}

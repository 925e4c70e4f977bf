//! The update block (`BasicUpdateBlock`): motion encoder, separable ConvGRU, flow head and mask head.
//!
//! Channel plan of the GRU's input buffer `hx` (384 channels per pixel), so that every concatenation of
//! the reference is a view: `[h (128) | inp (128) | motion features (126) | flow (2)]`. `x` = channels
//! 128..384 is the GRU input `[inp, motion]`. Once `z` and `r` are computed, `r⊙h` takes the place of
//! `h` there, so that the candidate convolution reads `[r⊙h | x]` in place (the real hidden state is kept
//! apart, and `h` is written back with the new state).
//! In the int8 profile each of those four channel ranges has its own quantization.

use super::build::{stored_channels, Builder, ConvSpec, NetElement};
use super::corr::{PyramidQuant, LEVELS, LOOKUP_CHANNELS};
use super::ctx::Ctx;
use super::real_flow_conv::{FlowTerm, RealFlowConv};
use crate::kernels::dotconv::{dot_conv, PackedDot};
use crate::kernels::ops::{activate, copy, Activation, RealMap};
use crate::kernels::{fastmath, winograd};
use crate::kernels::{ConvShape, Layout, PackedConv, Quant};
use rayon::prelude::*;
use std::ops::Range;

pub const HIDDEN: usize = 128;
pub const HX_CHANNELS: usize = 384;
pub const MASK_CHANNELS: usize = 576;
const MOTION: usize = 126;
/// Channels of the motion encoder's two branches' outputs, `conv`'s input.
const MOTION_IN_CHANNELS: usize = 256;
const FLOW_FEATURE_CHANNELS: usize = 128;
/// Channels of every wide intermediate (`UpdateScratch::wide`).
const WIDE: usize = 256;
const _: () = assert!(
    MASK_CHANNELS <= LOOKUP_CHANNELS && MOTION_IN_CHANNELS == WIDE && 2 * HIDDEN == WIDE,
    "the mask's bands reuse the lookup's; the motion encoder's input and the gates fill `wide`"
);

/// Quantization point names of the block's tensors.
pub const FLOW: &str = "update_block.flow";
pub const INP: &str = "cnet.inp";
const MOTION_IN: &str = "update_block.encoder.cor_flo";

/// Fixed ranges: the hidden state and `r⊙h` lie in [−1, 1] (tanh, convex combinations), gates in [0, 1].
pub fn hidden_q(b: &Builder) -> Quant {
    b.fixed(-1.0, 1.0)
}

/// `convf1`: on the flow as stored (the profile's element), or on the real flow when the int8
/// calibration keeps it out of int8.
enum FlowFeatures<T: NetElement> {
    Stored(PackedConv<T>),
    Real(RealFlowConv),
}

/// The layer the int8 calibration may keep out of int8 (see `real_flow_conv`).
pub const CONVF1: &str = "update_block.encoder.convf1";
/// The GRU convolutions' flow inputs (`hx` channels 382–383), which the calibration may keep in float.
pub const GRU_FLOW: &str = "update_block.gru.flow_input";
const FLOW_CHANNEL: usize = HX_CHANNELS - 2;

struct GruPass<T: NetElement> {
    /// `convz` and `convr` as one convolution (256 outputs: z then r).
    zr: PackedConv<T>,
    q: PackedConv<T>,
    names: [&'static str; 2],
    /// The flow's part of `zr` and `q`, in float, when the int8 calibration keeps it out of int8.
    flow_terms: Option<[FlowTerm; 2]>,
}

/// Quantizations of the block's inputs and state.
#[derive(Clone, Copy, Debug)]
pub struct StateQuant {
    pub hidden: Quant,
    pub inp: Quant,
    pub motion: Quant,
    pub flow: Quant,
    gate: Quant,
}

impl StateQuant {
    /// Channel groups of `hx` (also while `r⊙h`, which has the hidden state's range, stands in for `h`).
    fn hx_groups(&self) -> [(Quant, usize); 4] {
        [
            (self.hidden, HIDDEN),
            (self.inp, HIDDEN),
            (self.motion, MOTION),
            (self.flow, 2),
        ]
    }
}

pub struct UpdateBlock<T: NetElement> {
    convc1: PackedConv<T>,
    convc2: PackedConv<T>,
    convf1: FlowFeatures<T>,
    /// `convf1`'s output quantization, one per channel: the channels' ranges differ up to a
    /// hundredfold, and the flow is more sensitive to these features than to other int8 tensors of
    /// the block (`csflow quant-report --sensitivity`).
    flow_features_q: Vec<Quant>,
    convf2: PackedConv<T>,
    conv: PackedConv<T>,
    gru: [GruPass<T>; 2],
    flow_head1: PackedConv<T>,
    /// The flow increment stays real in every profile (int8 steps would limit how finely it converges).
    flow_head2: PackedDot<T>,
    mask1: PackedConv<T>,
    /// `mask.2` with the reference's 0.25 folded in (exact: a power of two).
    mask2: PackedConv<T>,
    pub q: StateQuant,
}

/// Arena scratch of one iteration: three whole-grid fields (`h·w` pixels each; channel counts in
/// `UpdateScratch::CHANNELS`) and a band of grid rows.
pub struct UpdateScratch<'a, T> {
    /// Every 256-channel intermediate in turn: `convc1`'s output, the motion encoder's input to
    /// `conv` (`convc2` writes its part in place), `z|r` and then `z|q`, the flow head's and the mask
    /// head's hidden layers.
    pub wide: &'a mut [T],
    /// `convf1`'s output.
    pub flow_features: &'a mut [T],
    /// The flow as the motion encoder reads it.
    pub flow: &'a mut [T],
    /// `BAND_ROWS` grid rows of the lookup (which `convc1` reads a band at a time) or of the mask
    /// (which the upsampling reads so), and the band buffers of the in-place `convc2`.
    pub band: &'a mut [T],
}

impl<T: NetElement> UpdateScratch<'_, T> {
    /// Per-pixel channels of the whole-grid fields, in order.
    pub const CHANNELS: [usize; 3] = [WIDE, FLOW_FEATURE_CHANNELS, stored_channels::<T>(2)];

    /// Elements of `band` for a grid `w` wide.
    pub fn band_len(w: usize) -> usize {
        BAND_ROWS * w * LOOKUP_CHANNELS
    }
}

/// Grid rows per band of the lookup and of the mask. Eight rows of the lookup are as large as 20 of
/// `convc2`'s output: enough for its two in-place bands of whole Winograd tile rows.
const BAND_ROWS: usize = 8;
const _: () = assert!(BAND_ROWS * LOOKUP_CHANNELS >= 2 * winograd::BAND_ALIGNMENT * WIDE);

/// The bands of an `h`-row grid, in order.
pub fn bands(h: usize) -> impl Iterator<Item = Range<usize>> {
    (0..h)
        .step_by(BAND_ROWS)
        .map(move |y| y..(y + BAND_ROWS).min(h))
}

const GRU_POINTS: [[&str; 2]; 2] = [
    ["update_block.gru.zr1", "update_block.gru.q1"],
    ["update_block.gru.zr2", "update_block.gru.q2"],
];

impl<T: NetElement> UpdateBlock<T> {
    pub fn load(b: &Builder, pyramid: &PyramidQuant, hidden: Quant, inp: Quant) -> UpdateBlock<T> {
        let conv = |name: &str, cout, cin, kh, kw, input: &[(Quant, usize)], out: &[Quant]| {
            let name = format!("update_block.{name}");
            let spec = ConvSpec {
                name: &name,
                shape: ConvShape::new(cout, cin, kh, kw, 1, kh / 2, kw / 2),
                has_bias: true,
                bn: None,
            };
            T::conv(b, &spec, input, out)
        };
        let point = |name: &str| b.point(&format!("update_block.{name}"));
        let corr_groups: Vec<(Quant, usize)> = (0..LEVELS)
            .flat_map(|l| pyramid.lookup[l].map(|q| (q, 81)))
            .collect();
        let motion_in = b.point(MOTION_IN);
        let flow = b.point(FLOW);
        let c1 = point("encoder.convc1");
        let f1 = b.channel_points(CONVF1, FLOW_FEATURE_CHANNELS);
        let motion = point("encoder.conv");
        let q = StateQuant {
            hidden,
            inp,
            motion,
            flow,
            gate: b.fixed(0.0, 1.0),
        };
        let hx = q.hx_groups();
        let float_flow = b.keeps_float(GRU_FLOW);
        let gru = |i: usize, kh, kw| {
            let [zr_name, q_name] = GRU_POINTS[i];
            let suffix = i + 1;
            let (zr_q, q_q) = (b.point(zr_name), b.point(q_name));
            let flow_terms = float_flow.then(|| {
                let shape = ConvShape::new(128, 384, kh, kw, 1, kh / 2, kw / 2);
                let term = |gate: &str| {
                    let name = format!("update_block.gru.conv{gate}{suffix}");
                    let spec = ConvSpec {
                        name: &name,
                        shape,
                        has_bias: true,
                        bn: None,
                    };
                    let term = FlowTerm::new(shape, &b.folded(&spec).0, FLOW_CHANNEL);
                    b.exclude_inputs(&name, FLOW_CHANNEL..HX_CHANNELS);
                    term
                };
                let (z, r, q) = (term("z"), term("r"), term("q"));
                [FlowTerm::concat(z, r), q]
            });
            let gate = |which: &str, out: Quant| {
                let name = format!("gru.conv{which}{suffix}");
                conv(&name, 128, 384, kh, kw, &hx, &[out])
            };
            GruPass {
                zr: PackedConv::concat_outputs(&gate("z", zr_q), &gate("r", zr_q)),
                q: gate("q", q_q),
                names: GRU_POINTS[i],
                flow_terms,
            }
        };
        let h = [(hidden, HIDDEN)];
        let fh1 = point("flow_head.conv1");
        let m0 = point("mask.0");
        UpdateBlock {
            convc1: conv("encoder.convc1", 256, 648, 1, 1, &corr_groups, &[c1]),
            convc2: conv("encoder.convc2", 192, 256, 3, 3, &[(c1, 256)], &[motion_in]),
            convf1: if b.keeps_float(CONVF1) {
                let spec = ConvSpec {
                    name: CONVF1,
                    shape: ConvShape::new(128, 2, 7, 7, 1, 3, 3),
                    has_bias: true,
                    bn: None,
                };
                FlowFeatures::Real(RealFlowConv::load(b, &spec, f1.clone()))
            } else {
                FlowFeatures::Stored(conv("encoder.convf1", 128, 2, 7, 7, &[(flow, 2)], &f1))
            },
            convf2: conv(
                "encoder.convf2",
                64,
                128,
                3,
                3,
                &f1.iter().map(|&q| (q, 1)).collect::<Vec<_>>(),
                &[motion_in],
            ),
            flow_features_q: f1,
            conv: conv(
                "encoder.conv",
                MOTION,
                256,
                3,
                3,
                &[(motion_in, 256)],
                &[motion],
            ),
            gru: [gru(0, 1, 5), gru(1, 5, 1)],
            flow_head1: conv("flow_head.conv1", 256, 128, 3, 3, &h, &[fh1]),
            flow_head2: T::dot_conv(
                b,
                &ConvSpec {
                    name: "update_block.flow_head.conv2",
                    shape: ConvShape::new(2, 256, 3, 3, 1, 1, 1),
                    has_bias: true,
                    bn: None,
                },
                fh1,
            ),
            mask1: conv("mask.0", 256, 128, 3, 3, &h, &[m0]),
            mask2: T::scaled(
                b,
                "update_block.mask.2",
                conv("mask.2", 576, 256, 1, 1, &[(m0, 256)], &[point("mask.2")]),
                0.25,
            ),
            q,
        }
    }

    pub fn mask_q(&self) -> Quant {
        self.mask2.out_q
    }

    /// `convc1` of the lookup of grid rows `rows` (in `s.band`) into those rows of `s.wide`: the
    /// motion encoder's first layer, a band at a time (a 1×1 convolution, so each band is exact).
    pub fn correlation_features(
        &self,
        ctx: &Ctx,
        w: usize,
        rows: Range<usize>,
        s: &mut UpdateScratch<T>,
    ) {
        let (lookup_l, out_l) = (
            Layout::dense(rows.len(), w, LOOKUP_CHANNELS),
            Layout::dense(rows.len(), w, WIDE).with_q(self.convc1.out_q),
        );
        let out = &mut s.wide[rows.start * w * WIDE..];
        ctx.conv2d(self.convc1.weights(), s.band, lookup_l, out, out_l, true);
        let first = rows.start == 0;
        ctx.observe_band("update_block.encoder.convc1", out, out_l, first);
    }

    /// The rest of a refinement step, once `correlation_features` has filled `s.wide` for every band.
    /// `s.flow` holds the current flow (`coords1 − coords0`); updates the hidden state in `hx` and
    /// writes the flow increment to `delta`. `real_flow` is the same flow as reals (`h × w × 2`).
    // The step reads and writes the whole recurrent state; bundling it would only rename it.
    #[allow(clippy::too_many_arguments)]
    pub fn step(
        &self,
        ctx: &Ctx,
        grid: (usize, usize),
        hidden: &mut [f32],
        hx: &mut [T],
        s: &mut UpdateScratch<T>,
        real_flow: &[f32],
        delta: &mut [f32],
    ) {
        let (h, w) = grid;
        let dense = |c| Layout::dense(h, w, c);
        let hxl = dense(HX_CHANNELS);
        let conv = |c: &PackedConv<T>,
                    input: &[T],
                    il: Layout,
                    out: &mut [T],
                    ol: Layout,
                    relu: bool,
                    name: &str| {
            let ol = ol.with_q(c.out_q);
            ctx.conv2d(c.weights(), input, il, out, ol, relu);
            ctx.observe(name, out, ol);
        };
        // Motion encoder: [relu(convc2(relu(convc1(corr)))) (192), relu(convf2(relu(convf1(flow)))) (64)],
        // both in `wide`, where convc1's output was.
        let motion_in = dense(MOTION_IN_CHANNELS);
        let convc2_l = motion_in.channels(0, 192).with_q(self.convc2.out_q);
        ctx.conv2d_in_place(
            self.convc2.weights(),
            s.wide,
            dense(WIDE).with_q(self.convc1.out_q),
            convc2_l,
            true,
            s.band,
        );
        ctx.observe(MOTION_IN, s.wide, convc2_l);
        let ffl = dense(FLOW_FEATURE_CHANNELS);
        let flow_features = &mut *s.flow_features;
        let flow_l = dense(UpdateScratch::<T>::CHANNELS[2]).with_q(self.q.flow);
        match &self.convf1 {
            FlowFeatures::Stored(c) => {
                ctx.conv2d(c.weights(), s.flow, flow_l, flow_features, ffl, true)
            }
            FlowFeatures::Real(c) => c.run(ctx.isa, real_flow, h, w, flow_features, ffl),
        }
        ctx.observe_channels(CONVF1, flow_features, ffl, &self.flow_features_q);
        conv(
            &self.convf2,
            flow_features,
            ffl,
            s.wide,
            motion_in.channels(192, 64),
            true,
            MOTION_IN,
        );
        let motion_l = motion_in.with_q(self.convc2.out_q);
        conv(
            &self.conv,
            s.wide,
            motion_l,
            hx,
            hxl.channels(2 * HIDDEN, MOTION),
            true,
            "update_block.encoder.conv",
        );
        let gru_flow = hxl.channels(2 * HIDDEN + MOTION, 2).with_q(self.q.flow);
        copy(s.flow, flow_l.channels(0, 2), hx, gru_flow);
        // Observed where the GRU reads it: an f32 run simulating int8 here leaves `convf1`'s input real.
        ctx.observe(FLOW, hx, gru_flow);
        for pass in &self.gru {
            self.gru_pass(ctx, pass, grid, hidden, hx, s, real_flow);
        }
        let hl = hxl.channels(0, HIDDEN).with_q(self.q.hidden);
        let wide = dense(256).with_q(self.flow_head1.out_q);
        conv(
            &self.flow_head1,
            hx,
            hl,
            s.wide,
            wide,
            true,
            "update_block.flow_head.conv1",
        );
        dot_conv(
            ctx.isa,
            self.flow_head2.view(),
            s.wide,
            wide,
            delta,
            dense(2),
        );
        ctx.observe("update_block.flow_head.conv2", delta, dense(2));
    }

    /// The mask head's hidden layer, from the hidden state in `hx` to `s.wide` (after the last step).
    pub fn mask_hidden(&self, ctx: &Ctx, grid: (usize, usize), hx: &[T], s: &mut UpdateScratch<T>) {
        let (h, w) = grid;
        let hl = Layout::dense(h, w, HX_CHANNELS)
            .channels(0, HIDDEN)
            .with_q(self.q.hidden);
        let wide = self.mask_hidden_layout(grid);
        ctx.conv2d(self.mask1.weights(), hx, hl, s.wide, wide, true);
        ctx.observe("update_block.mask.0", s.wide, wide);
    }

    fn mask_hidden_layout(&self, (h, w): (usize, usize)) -> Layout {
        Layout::dense(h, w, WIDE).with_q(self.mask1.out_q)
    }

    /// The upsampling mask of grid rows `rows`, to `s.band` (after `mask_hidden`).
    pub fn mask(
        &self,
        ctx: &Ctx,
        grid: (usize, usize),
        rows: Range<usize>,
        s: &mut UpdateScratch<T>,
    ) {
        let (h, w) = grid;
        let ml = Layout::dense(h, w, MASK_CHANNELS).with_q(self.mask2.out_q);
        let wide = self.mask_hidden_layout(grid);
        let first = rows.start == 0;
        let band_l = Layout::dense(rows.len(), w, MASK_CHANNELS).with_q(ml.q);
        ctx.conv2d_rows(self.mask2.weights(), s.wide, wide, s.band, ml, rows, false);
        ctx.observe_band("update_block.mask.2", s.band, band_l, first);
    }

    /// `z = σ(convz[h, x])`, `r = σ(convr[h, x])`, `q = tanh(convq[r⊙h, x])`, `h ← (1 − z)⊙h + z⊙q`.
    #[allow(clippy::too_many_arguments)]
    fn gru_pass(
        &self,
        ctx: &Ctx,
        pass: &GruPass<T>,
        grid: (usize, usize),
        hidden: &mut [f32],
        hx: &mut [T],
        s: &mut UpdateScratch<T>,
        real_flow: &[f32],
    ) {
        let (h, w) = grid;
        let sq = self.q;
        let hxl = Layout::dense(h, w, HX_CHANNELS);
        let zrl = Layout::dense(h, w, 2 * HIDDEN).with_q(pass.zr.out_q);
        ctx.conv2d(pass.zr.weights(), hx, hxl, s.wide, zrl, false);
        if let Some([zr, _]) = &pass.flow_terms {
            zr.add_to(ctx.isa, real_flow, h, w, s.wide, zrl);
        }
        ctx.observe(pass.names[0], s.wide, zrl);
        activate(ctx.isa, s.wide, zrl, Activation::Sigmoid, sq.gate);
        // `h` in `hx` has been read by `zr`; the candidate reads `r⊙h` in its place. Not
        // `for_each_pixel`, which keeps int8 out of the vector copy for its table loops: this loop
        // reads no table, and vectorises for int8 too.
        let (state, gates): (&[f32], &[T]) = (hidden, s.wide);
        let isa = ctx.isa;
        hx[..hxl.span()]
            .par_chunks_mut(w * HX_CHANNELS)
            .enumerate()
            .for_each(|(y, stored)| {
                isa.vectorised(
                    #[inline(always)]
                    |halves| {
                        let (gate, hidden_q) = (sq.gate, sq.hidden);
                        for (x, stored) in stored.chunks_exact_mut(HX_CHANNELS).enumerate() {
                            let p = y * w + x;
                            let hp = &state[p * HIDDEN..(p + 1) * HIDDEN];
                            let r = &gates[p * WIDE + HIDDEN..(p + 1) * WIDE];
                            let mut rh = [0f32; HIDDEN];
                            T::decode_slice(r, gate, &mut rh, halves);
                            for (v, &hp) in rh.iter_mut().zip(hp) {
                                *v *= hp;
                            }
                            let mut codes = [T::default(); HIDDEN];
                            T::encode_slice(&rh, hidden_q, &mut codes, halves);
                            stored[..HIDDEN].copy_from_slice(&codes);
                        }
                    },
                )
            });
        // The candidate takes `r`'s place.
        let ql = zrl.channels(HIDDEN, HIDDEN).with_q(pass.q.out_q);
        ctx.conv2d(pass.q.weights(), hx, hxl, s.wide, ql, false);
        if let Some([_, q]) = &pass.flow_terms {
            q.add_to(ctx.isa, real_flow, h, w, s.wide, ql);
        }
        ctx.observe(pass.names[1], s.wide, ql);
        let tanh = RealMap::<T, _>::new(ql.q, fastmath::tanh);
        let wide: &[T] = s.wide;
        hidden[..h * w * HIDDEN]
            .par_chunks_mut(w * HIDDEN)
            .zip(hx[..hxl.span()].par_chunks_mut(w * HX_CHANNELS))
            .enumerate()
            .for_each(|(y, (states, stored))| {
                isa.vectorised(
                    #[inline(always)]
                    |halves| {
                        let (gate, hidden_q) = (sq.gate, sq.hidden);
                        let pixels = states
                            .chunks_exact_mut(HIDDEN)
                            .zip(stored.chunks_exact_mut(HX_CHANNELS));
                        for (x, (state, stored)) in pixels.enumerate() {
                            let p = y * w + x;
                            let (z, q) = wide[p * WIDE..(p + 1) * WIDE].split_at(HIDDEN);
                            let (mut candidate, mut zs) = ([0f32; HIDDEN], [0f32; HIDDEN]);
                            tanh.apply_to(q, &mut candidate, halves);
                            T::decode_slice(z, gate, &mut zs, halves);
                            for ((s, &z), &c) in state.iter_mut().zip(&zs).zip(&candidate) {
                                *s = (1.0 - z) * *s + z * c;
                            }
                            let mut codes = [T::default(); HIDDEN];
                            T::encode_slice(state, hidden_q, &mut codes, halves);
                            stored[..HIDDEN].copy_from_slice(&codes);
                        }
                    },
                )
            });
    }
}

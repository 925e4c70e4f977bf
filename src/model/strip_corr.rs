//! Cross Strip Correlation (CSC, the paper's section III-B, `strip_corr_block_v2`).
//!
//! Four 1×1 conv + BatchNorm + ReLU "activations": vertical and horizontal queries from frame 1, keys from
//! frame 2. The keys are strip-pooled — averaged over all rows (one vector per column) for the vertical
//! branch, over all columns (one vector per row) for the horizontal one — and correlated with every query
//! pixel without scaling: `Sw[p][x2] = ⟨Qv(p), K̂v(x2)⟩` (the paper's C_v) and `Sh[p][y2] = ⟨Qh(p), K̂h(y2)⟩`
//! (C_h). The strip channel of the correlation volume is their broadcast sum `Sw[p][x2] + Sh[p][y2]`,
//! which is never materialised (see `corr`).

use super::build::{Builder, ConvSpec, NetElement};
use super::csflow::Ctx;
use crate::kernels::dotconv::{dot_conv, encode_rows, DotConv};
use crate::kernels::ops::{strip_mean, Strip};
use crate::kernels::{conv2d, ConvShape, Layout, PackedConv, Quant};

pub const CHANNELS: usize = 256;

pub struct StripCorrelation<T: NetElement> {
    /// `conv1_1` (vertical query) and `conv1_2` (horizontal query) as one 256 → 512 convolution.
    queries: PackedConv<T>,
    /// `conv2_1` (vertical key) and `conv2_2` (horizontal key).
    keys: PackedConv<T>,
}

/// Arena scratch for one evaluation.
pub struct StripScratch<'a, T> {
    pub queries: &'a mut [T],
    pub keys: &'a mut [T],
    /// The pooled keys of one branch: as reals, then stored as `T` with a quantization per key.
    pub pooled: &'a mut [f32],
    pub pooled_t: &'a mut [T],
    pub pooled_q: &'a mut [Quant],
}

/// Quantization point names.
pub const QUERIES: &str = "strip_corr_block_v2.queries";
pub const KEYS: &str = "strip_corr_block_v2.keys";

impl<T: NetElement> StripScratch<'_, T> {
    /// Element counts of the fields, in order, for an `h × w` feature grid.
    pub fn lens(h: usize, w: usize) -> [usize; 5] {
        let n = h * w;
        let longest = h.max(w);
        [
            n * 2 * CHANNELS,
            n * 2 * CHANNELS,
            longest * CHANNELS,
            longest * CHANNELS,
            longest,
        ]
    }
}

fn fused<T: NetElement>(b: &Builder, a: &str, c: &str, input: Quant, point: &str) -> PackedConv<T> {
    let shape = ConvShape::new(CHANNELS, CHANNELS, 1, 1, 1, 0, 0);
    let out = b.point(point);
    let load = |branch: &str| {
        let name = format!("strip_corr_block_v2.{branch}");
        let bn = format!("{name}.bn");
        let conv = format!("{name}.conv");
        let spec = ConvSpec {
            name: &conv,
            shape,
            has_bias: false,
            bn: Some(&bn),
        };
        T::conv(b, &spec, &[(input, CHANNELS)], out)
    };
    PackedConv::concat_outputs(&load(a), &load(c))
}

impl<T: NetElement> StripCorrelation<T> {
    /// `features` is the quantization of both frames' feature maps.
    pub fn load(b: &Builder, features: Quant) -> StripCorrelation<T> {
        StripCorrelation {
            queries: fused(b, "conv1_1", "conv1_2", features, QUERIES),
            keys: fused(b, "conv2_1", "conv2_2", features, KEYS),
        }
    }

    /// Fills `sw` (`h·w × w`, the column strips) and `sh` (`h·w × h`, the row strips) from the two
    /// feature maps (dense `h × w × 256`, view `grid`). The strips are reals in every profile.
    #[allow(clippy::too_many_arguments)]
    pub fn run(
        &self,
        ctx: &Ctx,
        f1: &[T],
        f2: &[T],
        grid: Layout,
        s: StripScratch<T>,
        sw: &mut [f32],
        sh: &mut [f32],
    ) {
        let (h, w) = (grid.h, grid.w);
        let both = Layout::dense(h, w, 2 * CHANNELS).with_q(self.queries.out_q);
        conv2d(ctx.isa, self.queries.weights(), f1, grid, s.queries, both, true);
        ctx.observe(QUERIES, s.queries, both);
        let keys = Layout::dense(h, w, 2 * CHANNELS).with_q(self.keys.out_q);
        conv2d(ctx.isa, self.keys.weights(), f2, grid, s.keys, keys, true);
        ctx.observe(KEYS, s.keys, keys);
        let mut correlate = |branch: usize, strip: Strip, count: usize, out: &mut [f32]| {
            strip_mean(s.keys, keys.channels(branch * CHANNELS, CHANNELS), s.pooled, strip);
            encode_rows(&s.pooled[..count * CHANNELS], CHANNELS, s.pooled_t, s.pooled_q);
            let conv = DotConv {
                shape: ConvShape::new(count, CHANNELS, 1, 1, 1, 0, 0),
                weights: &s.pooled_t[..count * CHANNELS],
                weight_q: &s.pooled_q[..count],
                bias: None,
            };
            let ql = both.channels(branch * CHANNELS, CHANNELS);
            dot_conv(ctx.isa, conv, s.queries, ql, out, Layout::dense(h, w, count));
        };
        correlate(0, Strip::OverRows, w, sw);
        correlate(1, Strip::OverColumns, h, sh);
    }
}

//! Cross Strip Correlation (CSC, the paper's section III-B, `strip_corr_block_v2`).
//!
//! Four 1×1 conv + BatchNorm + ReLU "activations": vertical and horizontal queries from frame 1, keys from
//! frame 2. The keys are strip-pooled — averaged over all rows (one vector per column) for the vertical
//! branch, over all columns (one vector per row) for the horizontal one — and correlated with every query
//! pixel without scaling: `Sw[p][x2] = ⟨Qv(p), K̂v(x2)⟩` (the paper's C_v) and `Sh[p][y2] = ⟨Qh(p), K̂h(y2)⟩`
//! (C_h). The strip channel of the correlation volume is their broadcast sum `Sw[p][x2] + Sh[p][y2]`,
//! which is never materialised (see `corr`).

use super::build::{Builder, ConvSpec, NetElement};
use super::ctx::{Ctx, FEATURES as CHANNELS};
use crate::kernels::dotconv::{dot_conv, encode_rows, DotConv};
use crate::kernels::ops::{strip_mean, Strip};
use crate::kernels::{ConvShape, Layout, PackedConv, Quant};

/// One branch (vertical or horizontal): its query and key convolutions (conv + BatchNorm + ReLU), each
/// with its own quantization point named after the convolution.
struct Branch<T: NetElement> {
    query: PackedConv<T>,
    key: PackedConv<T>,
    names: [String; 2],
}

pub struct StripCorrelation<T: NetElement> {
    /// `conv1_1`/`conv2_1` (vertical: strips over rows) and `conv1_2`/`conv2_2` (horizontal).
    branches: [Branch<T>; 2],
}

/// Arena scratch for one evaluation.
pub struct StripScratch<'a, T> {
    /// A branch's keys until they are pooled, then its queries.
    pub features: &'a mut [T],
    /// The pooled keys of one branch: as reals, then stored as `T` with a quantization per key.
    pub pooled: &'a mut [f32],
    pub pooled_t: &'a mut [T],
    pub pooled_q: &'a mut [Quant],
}

impl<T: NetElement> StripScratch<'_, T> {
    /// Element counts of the fields, in order, for an `h × w` feature grid.
    pub fn lens(h: usize, w: usize) -> [usize; 4] {
        let longest = h.max(w);
        [
            h * w * CHANNELS,
            longest * CHANNELS,
            longest * CHANNELS,
            longest,
        ]
    }
}

fn branch<T: NetElement>(b: &Builder, query: &str, key: &str, input: Quant) -> Branch<T> {
    let load = |module: &str| {
        let name = format!("strip_corr_block_v2.{module}.conv");
        let bn = format!("strip_corr_block_v2.{module}.bn");
        let spec = ConvSpec {
            name: &name,
            shape: ConvShape::new(CHANNELS, CHANNELS, 1, 1, 1, 0, 0),
            has_bias: false,
            bn: Some(&bn),
        };
        let conv = T::conv(b, &spec, &[(input, CHANNELS)], &[b.point(&name)]);
        (conv, name)
    };
    let ((query, q_name), (key, k_name)) = (load(query), load(key));
    Branch {
        query,
        key,
        names: [q_name, k_name],
    }
}

impl<T: NetElement> StripCorrelation<T> {
    /// `features` is the quantization of both frames' feature maps.
    pub fn load(b: &Builder, features: Quant) -> StripCorrelation<T> {
        StripCorrelation {
            branches: [
                branch(b, "conv1_1", "conv2_1", features),
                branch(b, "conv1_2", "conv2_2", features),
            ],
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
        let dense = Layout::dense(h, w, CHANNELS);
        let mut correlate = |i: usize, strip: Strip, count: usize, out: &mut [f32]| {
            let branch = &self.branches[i];
            let kl = dense.with_q(branch.key.out_q);
            ctx.conv2d(branch.key.weights(), f2, grid, s.features, kl, true);
            ctx.observe(&branch.names[1], s.features, kl);
            strip_mean(s.features, kl, s.pooled, strip);
            let ql = dense.with_q(branch.query.out_q);
            ctx.conv2d(branch.query.weights(), f1, grid, s.features, ql, true);
            ctx.observe(&branch.names[0], s.features, ql);
            encode_rows(
                &s.pooled[..count * CHANNELS],
                CHANNELS,
                s.pooled_t,
                s.pooled_q,
            );
            let conv = DotConv {
                shape: ConvShape::new(count, CHANNELS, 1, 1, 1, 0, 0),
                weights: &s.pooled_t[..count * CHANNELS],
                weight_q: &s.pooled_q[..count],
                bias: None,
            };
            ctx.count_macs(h * w * count * CHANNELS);
            dot_conv(
                ctx.isa,
                conv,
                s.features,
                ql,
                out,
                Layout::dense(h, w, count),
            );
        };
        correlate(0, Strip::OverRows, w, sw);
        correlate(1, Strip::OverColumns, h, sh);
    }
}

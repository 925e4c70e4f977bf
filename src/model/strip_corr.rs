//! Cross Strip Correlation (CSC, the paper's section III-B, `strip_corr_block_v2`).
//!
//! Four 1×1 conv + BatchNorm + ReLU "activations": vertical and horizontal queries from frame 1, keys from
//! frame 2. The keys are strip-pooled — averaged over all rows (one vector per column) for the vertical
//! branch, over all columns (one vector per row) for the horizontal one — and correlated with every query
//! pixel without scaling: `Sw[p][x2] = ⟨Qv(p), K̂v(x2)⟩` (the paper's C_v) and `Sh[p][y2] = ⟨Qh(p), K̂h(y2)⟩`
//! (C_h). The strip channel of the correlation volume is their broadcast sum `Sw[p][x2] + Sh[p][y2]`,
//! which is never materialised (see `corr`).

use super::encoder::load_conv;
use crate::kernels::conv::{pack_into, packed_bias_len, packed_len};
use crate::kernels::ops::{strip_mean, Strip};
use crate::kernels::{conv2d, ConvShape, ConvWeights, Isa, Layout, PackedConv};
use crate::weights::WeightFile;

pub const CHANNELS: usize = 256;

pub struct StripCorrelation {
    /// `conv1_1` (vertical query) and `conv1_2` (horizontal query) as one 256 → 512 convolution.
    queries: PackedConv,
    /// `conv2_1` (vertical key) and `conv2_2` (horizontal key).
    keys: PackedConv,
}

/// Arena scratch for one evaluation.
pub struct StripScratch<'a> {
    pub queries: &'a mut [f32],
    pub keys: &'a mut [f32],
    pub pooled: &'a mut [f32],
    pub packed: &'a mut [f32],
    pub zero_bias: &'a mut [f32],
}

impl StripScratch<'_> {
    /// Element counts of the fields, in order, for an `h × w` feature grid.
    pub fn lens(h: usize, w: usize) -> [usize; 5] {
        let n = h * w;
        let longest = h.max(w);
        [
            n * 2 * CHANNELS,
            n * 2 * CHANNELS,
            longest * CHANNELS,
            packed_len(&key_shape(longest)),
            packed_bias_len(longest),
        ]
    }
}

fn key_shape(count: usize) -> ConvShape {
    ConvShape::new(count, CHANNELS, 1, 1, 1, 0, 0)
}

fn fused(w: &WeightFile, a: &str, b: &str) -> PackedConv {
    let shape = ConvShape::new(CHANNELS, CHANNELS, 1, 1, 1, 0, 0);
    let load = |branch: &str| {
        let name = format!("strip_corr_block_v2.{branch}");
        load_conv(
            w,
            &format!("{name}.conv"),
            shape,
            false,
            Some(&format!("{name}.bn")),
        )
    };
    let (first, second) = (load(a), load(b));
    PackedConv::concat_outputs(&first, &second)
}

impl StripCorrelation {
    pub fn load(w: &WeightFile) -> StripCorrelation {
        StripCorrelation {
            queries: fused(w, "conv1_1", "conv1_2"),
            keys: fused(w, "conv2_1", "conv2_2"),
        }
    }

    /// Fills `sw` (`h·w × w`, the column strips) and `sh` (`h·w × h`, the row strips) from the two
    /// feature maps (dense `h × w × 256`).
    #[allow(clippy::too_many_arguments)]
    pub fn run(
        &self,
        isa: Isa,
        f1: &[f32],
        f2: &[f32],
        grid: Layout,
        s: StripScratch,
        sw: &mut [f32],
        sh: &mut [f32],
    ) {
        let (h, w) = (grid.h, grid.w);
        let both = Layout::dense(h, w, 2 * CHANNELS);
        conv2d(isa, self.queries.weights(), f1, grid, s.queries, both, true);
        conv2d(isa, self.keys.weights(), f2, grid, s.keys, both, true);
        let vertical = both.channels(0, CHANNELS);
        let horizontal = both.channels(CHANNELS, CHANNELS);
        s.zero_bias.fill(0.0);
        // The queries and keys of a branch share a channel range, so one view serves both.
        let mut correlate = |branch: Layout, strip: Strip, count: usize, out: &mut [f32]| {
            strip_mean(s.keys, branch, s.pooled, strip);
            let shape = key_shape(count);
            pack_into(&shape, &s.pooled[..count * CHANNELS], s.packed);
            let keys = ConvWeights {
                shape,
                panels: &s.packed[..packed_len(&shape)],
                bias: &s.zero_bias[..packed_bias_len(count)],
            };
            conv2d(
                isa,
                keys,
                s.queries,
                branch,
                out,
                Layout::dense(h, w, count),
                false,
            );
        };
        correlate(vertical, Strip::OverRows, w, sw);
        correlate(horizontal, Strip::OverColumns, h, sh);
    }
}

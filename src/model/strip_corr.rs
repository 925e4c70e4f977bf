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
use crate::kernels::conv::{ConvElement, RowScratch, MAX_ROW_PANELS, NO_REQUANT};
use crate::kernels::ops::{strip_mean, Strip};
use crate::kernels::{conv2d, ConvShape, Layout, PackedConv, Quant};

pub const CHANNELS: usize = 256;

pub struct StripCorrelation<T: NetElement> {
    /// `conv1_1` (vertical query) and `conv1_2` (horizontal query) as one 256 → 512 convolution.
    queries: PackedConv<T>,
    /// `conv2_1` (vertical key) and `conv2_2` (horizontal key).
    keys: PackedConv<T>,
    /// Quantization of the column strips `Sw` and the row strips `Sh` (all pyramid levels).
    pub columns_q: Quant,
    pub rows_q: Quant,
}

/// Arena scratch for one evaluation.
pub struct StripScratch<'a, T: ConvElement> {
    pub queries: &'a mut [T],
    pub keys: &'a mut [T],
    pub pooled: &'a mut [f32],
    pub packed: &'a mut [T::Weight],
    pub bias: &'a mut [T::Bias],
    pub zero_sums: &'a mut [i32],
    pub quantized: &'a mut [i8],
}

/// Quantization point names.
pub const QUERIES: &str = "strip_corr_block_v2.queries";
pub const KEYS: &str = "strip_corr_block_v2.keys";
pub const COLUMNS: &str = "strip_corr_block_v2.columns";
pub const ROWS: &str = "strip_corr_block_v2.rows";

impl<T: NetElement> StripScratch<'_, T> {
    /// Element counts of the queries, keys and pooled keys, and of the row-packing scratch
    /// (`RowScratch::lens`), for an `h × w` feature grid.
    pub fn lens(h: usize, w: usize) -> ([usize; 3], [usize; 4]) {
        let n = h * w;
        (
            [n * 2 * CHANNELS, n * 2 * CHANNELS, h.max(w) * CHANNELS],
            RowScratch::<T>::lens(h.max(w), CHANNELS),
        )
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
            columns_q: b.point(COLUMNS),
            rows_q: b.point(ROWS),
        }
    }

    /// Fills `sw` (`h·w × w`, the column strips) and `sh` (`h·w × h`, the row strips) from the two
    /// feature maps (dense `h × w × 256`, view `grid`).
    #[allow(clippy::too_many_arguments)]
    pub fn run(
        &self,
        ctx: &Ctx,
        f1: &[T],
        f2: &[T],
        grid: Layout,
        s: StripScratch<T>,
        sw: &mut [T],
        sh: &mut [T],
    ) {
        let (h, w) = (grid.h, grid.w);
        let both = Layout::dense(h, w, 2 * CHANNELS).with_q(self.queries.out_q);
        conv2d(
            ctx.isa,
            self.queries.weights(),
            f1,
            grid,
            s.queries,
            both,
            true,
        );
        ctx.observe(QUERIES, s.queries, both);
        conv2d(ctx.isa, self.keys.weights(), f2, grid, s.keys, both, true);
        ctx.observe(KEYS, s.keys, both);
        let vertical = both.channels(0, CHANNELS);
        let horizontal = both.channels(CHANNELS, CHANNELS);
        let mut requant = [NO_REQUANT; MAX_ROW_PANELS];
        // The queries and keys of a branch share a channel range, so one view serves both.
        let mut correlate = |branch: Layout,
                             strip: Strip,
                             count: usize,
                             out: &mut [T],
                             out_q: Quant,
                             name: &str| {
            strip_mean(s.keys, branch, s.pooled, strip);
            let shape = ConvShape::new(count, CHANNELS, 1, 1, 1, 0, 0);
            let scratch = RowScratch {
                panels: &mut *s.packed,
                bias: &mut *s.bias,
                zero_sums: &mut *s.zero_sums,
                quantized: &mut *s.quantized,
                requant: &mut requant,
            };
            let keys = T::pack_rows(
                &shape,
                &s.pooled[..count * CHANNELS],
                branch.q,
                out_q,
                scratch,
            );
            let ol = Layout::dense(h, w, count).with_q(out_q);
            conv2d(ctx.isa, keys, s.queries, branch, out, ol, false);
            ctx.observe(name, out, ol);
        };
        correlate(vertical, Strip::OverRows, w, sw, self.columns_q, COLUMNS);
        correlate(horizontal, Strip::OverColumns, h, sh, self.rows_q, ROWS);
    }
}

//! The two-channel correlation volume, its 4-level pyramid and the radius-4 lookup (`CorrBlock_v2`).
//!
//! Channel 0 is the all-pairs correlation `⟨F1(p), F2(q)⟩ / 16`, channel 1 the strip volume
//! `Sw[p][x2] + Sh[p][y2]`. Neither is stored as an `h·w × h·w` volume: 2×2 average pooling commutes with
//! the dot product, so level `l` of channel 0 is the dot product with the pooled frame-2 features, and
//! pooling the broadcast sum is the sum of the pooled strips. The lookup computes exactly the reference's
//! sampled values from those small arrays (hundreds of kilobytes instead of half a gigabyte).

use crate::kernels::conv::ConvElement;
use crate::kernels::ops::{avg_pool2, pool_pairs};
use crate::kernels::sample::{align_corners_round_trip, bilinear};
use crate::kernels::{Element, Isa, Layout, Quant};
use rayon::prelude::*;

pub const LEVELS: usize = 4;
pub const RADIUS: i32 = 4;
const WINDOW: usize = 2 * RADIUS as usize + 1;
/// Lookup features per pixel: levels × volume channels × window.
pub const LOOKUP_CHANNELS: usize = LEVELS * 2 * WINDOW * WINDOW;
const FEATURES: usize = 256;
/// The reference divides the all-pairs dot products by √256.
const ALL_PAIRS_SCALE: f32 = 1.0 / 16.0;

/// Grid size of each level: repeated floor halving.
pub fn level_sizes(h: usize, w: usize) -> [(usize, usize); LEVELS] {
    let mut sizes = [(h, w); LEVELS];
    for l in 1..LEVELS {
        sizes[l] = (sizes[l - 1].0 / 2, sizes[l - 1].1 / 2);
    }
    sizes
}

/// Element counts of the pooled features, column strips and row strips, all levels, for an `h × w` grid.
pub fn pyramid_lens(h: usize, w: usize) -> [usize; 3] {
    let n = h * w;
    level_sizes(h, w)
        .iter()
        .fold([0; 3], |[f, c, r], &(hl, wl)| {
            [f + hl * wl * FEATURES, c + n * wl, r + n * hl]
        })
}

/// Quantization points of the lookup's output: per level, the all-pairs and the strip channel.
pub const LOOKUP_POINTS: [[&str; 2]; LEVELS] = [
    ["corr.0.all_pairs", "corr.0.strip"],
    ["corr.1.all_pairs", "corr.1.strip"],
    ["corr.2.all_pairs", "corr.2.strip"],
    ["corr.3.all_pairs", "corr.3.strip"],
];

/// Channels of lookup group `(level, volume channel)`.
pub fn lookup_group(l: Layout, level: usize, channel: usize) -> Layout {
    l.channels((2 * level + channel) * WINDOW * WINDOW, WINDOW * WINDOW)
}

/// Quantizations of the pooled features (shared by all levels; the strips are reals) and of the
/// lookup's groups.
#[derive(Clone, Copy, Debug)]
pub struct PyramidQuant {
    pub features: Quant,
    pub lookup: [[Quant; 2]; LEVELS],
}

/// The pyramid, levels stored one after the other in each array.
pub struct Pyramid<'a, T> {
    sizes: [(usize, usize); LEVELS],
    n: usize,
    features: &'a [T],
    columns: &'a [f32],
    rows: &'a [f32],
    q: PyramidQuant,
}

/// Pools levels 1..3 in place after level 0 of each array was written (features by the feature encoder,
/// strips by the strip correlation).
pub fn build<'a, T: Element>(
    h: usize,
    w: usize,
    features: &'a mut [T],
    columns: &'a mut [f32],
    rows: &'a mut [f32],
    q: PyramidQuant,
) -> Pyramid<'a, T> {
    let sizes = level_sizes(h, w);
    let n = h * w;
    let mut offsets = [0usize; 3];
    for l in 1..LEVELS {
        let ((ph, pw), (hl, wl)) = (sizes[l - 1], sizes[l]);
        let prev = [ph * pw * FEATURES, n * pw, n * ph];
        let (done, rest) = features.split_at_mut(offsets[0] + prev[0]);
        avg_pool2(
            &done[offsets[0]..],
            Layout::dense(ph, pw, FEATURES).with_q(q.features),
            rest,
            Layout::dense(hl, wl, FEATURES).with_q(q.features),
        );
        let (done, rest) = columns.split_at_mut(offsets[1] + prev[1]);
        pool_pairs(&done[offsets[1]..], n, pw, rest, Quant::IDENTITY);
        let (done, rest) = rows.split_at_mut(offsets[2] + prev[2]);
        pool_pairs(&done[offsets[2]..], n, ph, rest, Quant::IDENTITY);
        for (o, p) in offsets.iter_mut().zip(prev) {
            *o += p;
        }
    }
    Pyramid {
        sizes,
        n,
        features,
        columns,
        rows,
        q,
    }
}

impl<T: ConvElement> Pyramid<'_, T> {
    /// Samples the 9×9 window around `coords` (absolute level-0 positions, x then y, `h·w × 2`) on every
    /// level for every pixel of `f1` (`h·w × 256`). Output channel `162·l + 81·ch + 9·a + b` holds volume
    /// channel `ch` at offset `(a − 4, b − 4)` in (x, y): the reference's transposed-meshgrid order.
    pub fn lookup(&self, isa: Isa, f1: &[T], coords: &[f32], out: &mut [T]) {
        out[..self.n * LOOKUP_CHANNELS]
            .par_chunks_mut(LOOKUP_CHANNELS)
            .enumerate()
            .for_each(|(p, px)| {
                let query = &f1[p * FEATURES..(p + 1) * FEATURES];
                self.lookup_pixel(isa, p, query, coords[2 * p], coords[2 * p + 1], px);
            });
    }

    fn lookup_pixel(&self, isa: Isa, p: usize, query: &[T], cx: f32, cy: f32, out: &mut [T]) {
        let fq = self.q.features;
        let (mut features, mut columns, mut rows) = (self.features, self.columns, self.rows);
        for (l, &(hl, wl)) in self.sizes.iter().enumerate() {
            let level_scale = (1u32 << l) as f32;
            let (x, y) = (cx / level_scale, cy / level_scale);
            let column_strip = &columns[p * wl..(p + 1) * wl];
            let row_strip = &rows[p * hl..(p + 1) * hl];
            let all_pairs = |gx: usize, gy: usize| {
                let at = (gy * wl + gx) * FEATURES;
                T::dot_real(isa, query, fq, &features[at..at + FEATURES], fq) * ALL_PAIRS_SCALE
            };
            let table = DotTable::new(x, y, wl, hl, all_pairs);
            let level_out = &mut out[l * 2 * WINDOW * WINDOW..(l + 1) * 2 * WINDOW * WINDOW];
            let [pairs_q, strip_q] = self.q.lookup[l];
            for a in 0..WINDOW {
                let sx = align_corners_round_trip(x + (a as i32 - RADIUS) as f32, wl);
                for b in 0..WINDOW {
                    let sy = align_corners_round_trip(y + (b as i32 - RADIUS) as f32, hl);
                    let taps = bilinear(sx, sy);
                    let pairs = taps.sample(wl, hl, |gx, gy| {
                        table.get(gx, gy).unwrap_or_else(|| all_pairs(gx, gy))
                    });
                    let strip = taps.sample(wl, hl, |gx, gy| column_strip[gx] + row_strip[gy]);
                    level_out[WINDOW * a + b] = T::encode(pairs, pairs_q);
                    level_out[WINDOW * WINDOW + WINDOW * a + b] = T::encode(strip, strip_q);
                }
            }
            features = &features[hl * wl * FEATURES..];
            columns = &columns[self.n * wl..];
            rows = &rows[self.n * hl..];
        }
    }
}

const SPAN: usize = WINDOW + 1;

/// The all-pairs values on the integer grid a window's bilinear taps fall on, computed once per level.
struct DotTable {
    x0: i64,
    y0: i64,
    values: [f32; SPAN * SPAN],
}

impl DotTable {
    fn new(x: f32, y: f32, w: usize, h: usize, value: impl Fn(usize, usize) -> f32) -> DotTable {
        let (x0, y0) = (
            x.floor() as i64 - RADIUS as i64,
            y.floor() as i64 - RADIUS as i64,
        );
        let mut values = [0f32; SPAN * SPAN];
        for (j, row) in values.chunks_exact_mut(SPAN).enumerate() {
            let gy = y0 + j as i64;
            if gy < 0 || gy >= h as i64 {
                continue;
            }
            for (i, v) in row.iter_mut().enumerate() {
                let gx = x0 + i as i64;
                if gx >= 0 && gx < w as i64 {
                    *v = value(gx as usize, gy as usize);
                }
            }
        }
        DotTable { x0, y0, values }
    }

    /// The stored value, or `None` when the rounding of a sample point put its tap just outside the grid.
    fn get(&self, gx: usize, gy: usize) -> Option<f32> {
        let (i, j) = (gx as i64 - self.x0, gy as i64 - self.y0);
        ((0..SPAN as i64).contains(&i) && (0..SPAN as i64).contains(&j))
            .then(|| self.values[j as usize * SPAN + i as usize])
    }
}

//! The two-channel correlation volume, its 4-level pyramid and the radius-4 lookup (`CorrBlock_v2`).
//!
//! Channel 0 is the all-pairs correlation `⟨F1(p), F2(q)⟩ / 16`, channel 1 the strip volume
//! `Sw[p][x2] + Sh[p][y2]`. Neither is stored as an `h·w × h·w` volume: 2×2 average pooling commutes with
//! the dot product, so level `l` of channel 0 is the dot product with the pooled frame-2 features, and
//! pooling the broadcast sum is the sum of the pooled strips. Only level 0 of the strips is stored: a
//! window reads a dozen strip values per level, each pooled when it is read (`pooled_strip`). The
//! lookup computes exactly the reference's sampled values from those small arrays (megabytes instead
//! of half a gigabyte).

use super::ctx::FEATURES;
use crate::kernels::dot::dot_rows;
use crate::kernels::dotconv::DotElement;
use crate::kernels::ops::avg_pool2;
use crate::kernels::qdot::dot_rows_u8_i8;
use crate::kernels::sample::{align_corners_round_trip, bilinear};
use crate::kernels::simd::FloatElement;
use crate::kernels::{Isa, IsaToken, Layout, Quant};
use half::f16;
use rayon::prelude::*;
use std::ops::Range;

pub const LEVELS: usize = 4;
pub const RADIUS: i32 = 4;
const WINDOW: usize = 2 * RADIUS as usize + 1;
/// All-pairs dot-product work of one pixel's lookup: bilinear sampling of a 9×9 window reads a 10×10
/// block of grid points on each level.
pub const LOOKUP_MACS_PER_PIXEL: usize = LEVELS * (WINDOW + 1) * (WINDOW + 1) * FEATURES;
/// Lookup features per pixel: levels × volume channels × window.
pub const LOOKUP_CHANNELS: usize = LEVELS * 2 * WINDOW * WINDOW;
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

/// Elements of the pooled features, all levels, for an `h × w` grid.
pub fn features_len(h: usize, w: usize) -> usize {
    level_sizes(h, w)
        .iter()
        .map(|&(hl, wl)| hl * wl * FEATURES)
        .sum()
}

/// Entries `range` (at most `TABLE`) of level `l` of one pixel's strip, `level0` its level 0, from the
/// result's start (what follows them is unspecified): the means of pairs taken level by level, with
/// floor sizes, in the order a stored pyramid would pool them (so the same values). Its copies have a
/// fixed length where they can, since a call to `memmove` per window costs more than the means.
#[inline(always)]
fn pooled_strip(level0: &[f32], l: usize, range: Range<usize>) -> [f32; TABLE] {
    if l == 0 {
        return match level0.get(range.start..range.start + TABLE) {
            Some(values) => values.try_into().unwrap(),
            None => {
                let mut values = [0f32; TABLE];
                values[..range.len()].copy_from_slice(&level0[range]);
                values
            }
        };
    }
    // The first level's means straight from level 0, the others in place.
    let mut means = [0f32; TABLE << (LEVELS - 2)];
    let mut len = range.len() << (l - 1);
    let source = &level0[range.start << l..][..2 * len];
    for (m, pair) in means[..len].iter_mut().zip(source.chunks_exact(2)) {
        *m = (pair[0] + pair[1]) * 0.5;
    }
    for _ in 1..l {
        len /= 2;
        for i in 0..len {
            means[i] = (means[2 * i] + means[2 * i + 1]) * 0.5;
        }
    }
    means[..TABLE].try_into().unwrap()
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

/// The pyramid: the pooled features, levels one after the other, and level 0 of each pixel's strips.
pub struct Pyramid<'a, T> {
    sizes: [(usize, usize); LEVELS],
    n: usize,
    features: &'a [T],
    /// `h·w × w`: `Sw` of each pixel.
    columns: &'a [f32],
    /// `h·w × h`: `Sh` of each pixel.
    rows: &'a [f32],
    /// int8: `Σ` of each pooled feature vector's codes, all levels (empty otherwise).
    sums: &'a [i32],
    q: PyramidQuant,
}

/// How each stored type computes the lookup's all-pairs values.
pub trait CorrElement: DotElement {
    /// Whether the pyramid keeps the code sum of every pooled feature vector (int8: the dot products'
    /// zero-point correction).
    const FEATURE_SUMS: bool = false;
    /// `Pyramid::lookup` with this type's dot products.
    fn lookup(
        pyramid: &Pyramid<Self>,
        isa: IsaToken,
        f1: &[Self],
        coords: &[f32],
        pixels: Range<usize>,
        out: &mut [Self],
    );
}

macro_rules! float_corr_element {
    ($t:ty) => {
        impl CorrElement for $t {
            fn lookup(
                pyr: &Pyramid<$t>,
                isa: IsaToken,
                f1: &[$t],
                coords: &[f32],
                pixels: Range<usize>,
                out: &mut [$t],
            ) {
                pyr.lookup_with(isa, f1, coords, pixels, out, |p| FloatDots {
                    isa,
                    query: query(f1, p),
                    features: pyr.features,
                });
            }
        }
    };
}
float_corr_element!(f32);
float_corr_element!(f16);

impl CorrElement for u8 {
    const FEATURE_SUMS: bool = true;
    fn lookup(
        pyr: &Pyramid<u8>,
        isa: IsaToken,
        f1: &[u8],
        coords: &[f32],
        pixels: Range<usize>,
        out: &mut [u8],
    ) {
        let q = pyr.q.features;
        pyr.lookup_with(isa, f1, coords, pixels, out, |p| {
            QuantDots::new(isa, query(f1, p), pyr.features, pyr.sums, q)
        });
    }
}

/// Length of the pyramid's side table of feature sums for element type `T`: one per pooled pixel for
/// u8 codes, none for floats.
pub fn sums_len<T: CorrElement>(h: usize, w: usize) -> usize {
    if T::FEATURE_SUMS {
        features_len(h, w) / FEATURES
    } else {
        0
    }
}

/// Pools the features' levels 1..3 in place after the feature encoder wrote level 0, and fills `sums`
/// (`sums_len` long); `columns` and `rows` are the strip correlation's level 0 (`h·w × w`, `h·w × h`).
pub fn build<'a, T: CorrElement>(
    h: usize,
    w: usize,
    features: &'a mut [T],
    columns: &'a [f32],
    rows: &'a [f32],
    sums: &'a mut [i32],
    q: PyramidQuant,
) -> Pyramid<'a, T> {
    let sizes = level_sizes(h, w);
    let n = h * w;
    let mut offset = 0;
    for l in 1..LEVELS {
        let ((ph, pw), (hl, wl)) = (sizes[l - 1], sizes[l]);
        let (done, rest) = features.split_at_mut(offset + ph * pw * FEATURES);
        avg_pool2(
            &done[offset..],
            Layout::dense(ph, pw, FEATURES).with_q(q.features),
            rest,
            Layout::dense(hl, wl, FEATURES).with_q(q.features),
        );
        offset += ph * pw * FEATURES;
    }
    let sums = &mut sums[..sums_len::<T>(h, w)];
    if T::FEATURE_SUMS {
        sums.par_iter_mut()
            .zip(features.par_chunks(FEATURES))
            .for_each(|(s, v)| *s = v.iter().fold(0i32, |s, &c| s.wrapping_add(c.code() as i32)));
    }
    Pyramid {
        sizes,
        n,
        features,
        columns: &columns[..n * w],
        rows: &rows[..n * h],
        sums,
        q,
    }
}

impl<T: CorrElement> Pyramid<'_, T> {
    /// Samples the 9×9 window around `coords` (absolute level-0 positions, x then y, `h·w × 2`) on every
    /// level for every pixel of `f1` (`h·w × 256`). Output channel `162·l + 81·ch + 9·a + b` holds volume
    /// channel `ch` at offset `(a − 4, b − 4)` in (x, y): the reference's transposed-meshgrid order.
    /// Only `pixels` are looked up, written to `out` from its start: a band at a time, the lookup
    /// needs room for a band, not for the whole grid.
    pub fn lookup(
        &self,
        isa: IsaToken,
        f1: &[T],
        coords: &[f32],
        pixels: Range<usize>,
        out: &mut [T],
    ) {
        assert!(pixels.end <= self.n, "pixels of the grid");
        T::lookup(self, isa, f1, coords, pixels, out);
    }

    /// The lookup with the all-pairs values of pixel `p`'s windows computed by `dots(p)`. Pixels go
    /// in groups of `GROUP` neighbours whose tables are filled one grid row at a time for all of
    /// them: neighbours' windows overlap, so a row's feature vectors are read from L1 by the others.
    fn lookup_with<D: Dots>(
        &self,
        isa: IsaToken,
        f1: &[T],
        coords: &[f32],
        pixels: Range<usize>,
        out: &mut [T],
        dots: impl Fn(usize) -> D + Sync,
    ) {
        out[..pixels.len() * LOOKUP_CHANNELS]
            .par_chunks_mut(GROUP * LOOKUP_CHANNELS)
            .enumerate()
            .for_each(|(g, group_out)| {
                let first = pixels.start + g * GROUP;
                // The tables' and samples' loops in AVX2's copy: 4–8% faster there (int8, f32, on a
                // Zen 3), where AVX-512's copy was slower (its table reads became gathers).
                match isa.isa() {
                    Isa::Avx2 => isa.vectorised(
                        #[inline(always)]
                        |_| self.lookup_group(isa, f1, coords, first, group_out, &dots),
                    ),
                    _ => self.lookup_group(isa, f1, coords, first, group_out, &dots),
                }
            });
    }

    /// `lookup_with` of the `GROUP` (or fewer, at the end) pixels from `first` (inlined, as are `fill`
    /// and `sample`, into the copy that calls it).
    #[inline(always)]
    fn lookup_group<D: Dots>(
        &self,
        isa: IsaToken,
        f1: &[T],
        coords: &[f32],
        first: usize,
        group_out: &mut [T],
        dots: &(impl Fn(usize) -> D + Sync),
    ) {
        let count = group_out.len() / LOOKUP_CHANNELS;
        let d: [D; GROUP] = std::array::from_fn(|i| dots(first + i.min(count - 1)));
        let mut at = 0;
        for (l, &(hl, wl)) in self.sizes.iter().enumerate() {
            let level_scale = (1u32 << l) as f32;
            let position = |i: usize| {
                let p = first + i;
                (coords[2 * p] / level_scale, coords[2 * p + 1] / level_scale)
            };
            let windows: [Option<Window>; GROUP] = std::array::from_fn(|i| {
                let (x, y) = position(i.min(count - 1));
                Window::new(x, y, wl, hl)
            });
            let mut tables = [Tables::default(); GROUP];
            self.fill(&d, first, count, &windows, l, at, &mut tables);
            let levels = group_out.chunks_exact_mut(LOOKUP_CHANNELS);
            for (i, px) in levels.enumerate() {
                let level_out = &mut px[l * 2 * WINDOW * WINDOW..(l + 1) * 2 * WINDOW * WINDOW];
                match &windows[i] {
                    Some(window) => self.sample(isa, window, &tables[i], l, level_out),
                    // The reference computation, where non-finite coordinates spread the
                    // taps beyond the table.
                    None => {
                        let (p, (x, y)) = (first + i, position(i));
                        self.level_generic(isa, p, query(f1, p), l, x, y, at, level_out)
                    }
                }
            }
            at += hl * wl;
        }
    }

    /// The tables of the `count` pixels from `first` with a window on level `l`, whose pooled pixels
    /// start at `at`: exactly the grid points their taps read (zeros outside the grid), the all-pairs
    /// ones a table row at a time, grid row by grid row across the pixels.
    #[allow(clippy::too_many_arguments)]
    #[inline(always)]
    fn fill<D: Dots>(
        &self,
        dots: &[D; GROUP],
        first: usize,
        count: usize,
        windows: &[Option<Window>; GROUP],
        l: usize,
        at: usize,
        tables: &mut [Tables; GROUP],
    ) {
        let (hl, wl) = self.sizes[l];
        let inside = |w: &Window| (w.x.inside(wl), w.y.inside(hl));
        let rows = windows[..count]
            .iter()
            .flatten()
            .map(|w| inside(w).1)
            .fold((usize::MAX, 0), |(lo, hi), (a, b)| (lo.min(a), hi.max(b)));
        // Each pixel's strip values over its window, pooled once per level.
        let strips: [Option<StripWindow>; GROUP] = std::array::from_fn(|i| {
            let w = windows[i].as_ref().filter(|_| i < count)?;
            let ((gx0, gx1), (gy0, gy1)) = inside(w);
            let p = first + i;
            Some(StripWindow {
                columns: self.column_strip(p, l, gx0..gx1),
                rows: self.row_strip(p, l, gy0..gy1),
            })
        });
        let mut row = [0f32; TABLE];
        for gy in rows.0..rows.1 {
            for (i, (window, strip)) in windows[..count].iter().zip(&strips).enumerate() {
                let (Some(w), Some(strip)) = (window, strip) else {
                    continue;
                };
                let ((gx0, gx1), (gy0, gy1)) = inside(w);
                if gx0 >= gx1 || !(gy0..gy1).contains(&gy) {
                    continue;
                }
                let row_strip = strip.rows[gy - gy0];
                // Tables stored column by column (`x·th + y`), so a sample column reads
                // consecutive values.
                let (th, i0, j) = (
                    w.y.span,
                    (gx0 as i64 - w.x.lo) as usize,
                    (gy as i64 - w.y.lo) as usize,
                );
                let row = &mut row[..gx1 - gx0];
                dots[i].dots(at + gy * wl + gx0, row);
                let t = &mut tables[i];
                for (k, (&v, &c)) in row.iter().zip(&strip.columns).enumerate() {
                    t.pairs[(i0 + k) * th + j] = v;
                    t.strip[(i0 + k) * th + j] = c + row_strip;
                }
            }
        }
    }

    /// `Sw` of pixel `p` at columns `gx` of level `l` (see `pooled_strip`).
    fn column_strip(&self, p: usize, l: usize, gx: Range<usize>) -> [f32; TABLE] {
        let w = self.sizes[0].1;
        pooled_strip(&self.columns[p * w..(p + 1) * w], l, gx)
    }

    /// `Sh` of pixel `p` at rows `gy` of level `l`.
    fn row_strip(&self, p: usize, l: usize, gy: Range<usize>) -> [f32; TABLE] {
        let h = self.sizes[0].0;
        pooled_strip(&self.rows[p * h..(p + 1) * h], l, gy)
    }

    /// One level of one pixel from its tables: the 9×9 bilinear samples of both volume channels.
    #[inline(always)]
    fn sample(&self, isa: IsaToken, w: &Window, t: &Tables, l: usize, out: &mut [T]) {
        let (tx, ty) = (&w.x, &w.y);
        let th = ty.span;
        let j0 = ty.index[0];
        let consecutive = (0..WINDOW).all(|b| ty.index[b] == j0 + b);
        let mut values = [[[0f32; WINDOW]; WINDOW]; 2];
        for a in 0..WINDOW {
            let west = tx.index[a] * th;
            let (ex, wx) = (tx.low[a], tx.high[a]);
            for (t, v) in [&t.pairs, &t.strip].into_iter().zip(&mut values) {
                let v = &mut v[a];
                if consecutive {
                    sample_column(
                        &t[west + j0..west + j0 + SPAN],
                        &t[west + th + j0..west + th + j0 + SPAN],
                        (ex, wx),
                        ty,
                        v,
                    );
                } else {
                    for (b, v) in v.iter_mut().enumerate() {
                        let (nw, ne) = (west + ty.index[b], west + th + ty.index[b]);
                        let (ey, wy) = (ty.low[b], ty.high[b]);
                        let mut acc = 0.0;
                        acc += t[nw] * (ey * ex);
                        acc += t[ne] * (ey * wx);
                        acc += t[nw + 1] * (wy * ex);
                        acc += t[ne + 1] * (wy * wx);
                        *v = acc;
                    }
                }
            }
        }
        // The stored type's rounding (a division per value for int8 codes) vectorises in the ISA's
        // copy, 81 values of each channel at a time.
        let (pairs_out, strip_out) = out.split_at_mut(WINDOW * WINDOW);
        for ((out, v), q) in [pairs_out, strip_out]
            .into_iter()
            .zip(&values)
            .zip(self.q.lookup[l])
        {
            isa.vectorised(
                #[inline(always)]
                |halves| T::encode_slice(v.as_flattened(), q, out, halves),
            );
        }
    }

    /// The reference computation of one level of one pixel, a dot product per table entry.
    #[allow(clippy::too_many_arguments)]
    fn level_generic(
        &self,
        isa: IsaToken,
        p: usize,
        query: &[T],
        l: usize,
        x: f32,
        y: f32,
        at: usize,
        level_out: &mut [T],
    ) {
        let fq = self.q.features;
        let (hl, wl) = self.sizes[l];
        let features = &self.features[at * FEATURES..];
        let all_pairs = |gx: usize, gy: usize| {
            let at = (gy * wl + gx) * FEATURES;
            T::dot_real(isa, query, fq, &features[at..at + FEATURES], fq) * ALL_PAIRS_SCALE
        };
        let table = DotTable::new(x, y, wl, hl, all_pairs);
        let [pairs_q, strip_q] = self.q.lookup[l];
        for a in 0..WINDOW {
            let sx = align_corners_round_trip(x + (a as i32 - RADIUS) as f32, wl);
            for b in 0..WINDOW {
                let sy = align_corners_round_trip(y + (b as i32 - RADIUS) as f32, hl);
                let taps = bilinear(sx, sy);
                let pairs = taps.sample(wl, hl, |gx, gy| {
                    table.get(gx, gy).unwrap_or_else(|| all_pairs(gx, gy))
                });
                let strip = taps.sample(wl, hl, |gx, gy| {
                    self.column_strip(p, l, gx..gx + 1)[0] + self.row_strip(p, l, gy..gy + 1)[0]
                });
                level_out[WINDOW * a + b] = T::encode(pairs, pairs_q);
                level_out[WINDOW * WINDOW + WINDOW * a + b] = T::encode(strip, strip_q);
            }
        }
    }
}

/// One sample column (fixed x taps, the 9 y positions) when the y taps are consecutive table rows:
/// `west`/`east` hold the two tap columns from the first sample's upper tap on. Bilinear sums in the
/// reference's tap order and weights.
#[inline(always)]
fn sample_column(
    west: &[f32],
    east: &[f32],
    (ex, wx): (f32, f32),
    ty: &Taps,
    out: &mut [f32; WINDOW],
) {
    let (west, east) = (&west[..SPAN], &east[..SPAN]);
    for b in 0..WINDOW {
        let (ey, wy) = (ty.low[b], ty.high[b]);
        let mut acc = 0.0;
        acc += west[b] * (ey * ex);
        acc += east[b] * (ey * wx);
        acc += west[b + 1] * (wy * ex);
        acc += east[b + 1] * (wy * wx);
        out[b] = acc;
    }
}

/// One pixel's strip values on one level over the grid points its window's taps read inside the grid.
struct StripWindow {
    columns: [f32; TABLE],
    rows: [f32; TABLE],
}

fn query<E>(f1: &[E], p: usize) -> &[E] {
    &f1[p * FEATURES..(p + 1) * FEATURES]
}

/// Most grid points a window's taps span in one direction: 10, and one more on either side where the
/// coordinate round trip moves a sample point across a grid line.
const TABLE: usize = WINDOW + 3;

/// Neighbouring pixels whose lookups run together (see `lookup_with`).
const GROUP: usize = 8;

/// A pixel's window on one level: its taps in x and y, when they fit the table.
struct Window {
    x: Taps,
    y: Taps,
}

impl Window {
    #[inline(always)]
    fn new(x: f32, y: f32, w: usize, h: usize) -> Option<Window> {
        Some(Window {
            x: Taps::new(x, w)?,
            y: Taps::new(y, h)?,
        })
    }
}

/// A pixel's grid values on one level: all-pairs and strip channel, column by column.
#[derive(Clone, Copy)]
struct Tables {
    pairs: [f32; TABLE * TABLE],
    strip: [f32; TABLE * TABLE],
}

impl Default for Tables {
    fn default() -> Tables {
        Tables {
            pairs: [0.0; TABLE * TABLE],
            strip: [0.0; TABLE * TABLE],
        }
    }
}

/// One direction of a window's bilinear taps: for each of the 9 sample points, its left (upper) tap as
/// a table index, and the weights of the two taps, exactly as `bilinear` computes them.
struct Taps {
    /// Grid position of table index 0.
    lo: i64,
    /// Table points spanned.
    span: usize,
    index: [usize; WINDOW],
    low: [f32; WINDOW],
    high: [f32; WINDOW],
}

impl Taps {
    #[inline(always)]
    fn new(x: f32, size: usize) -> Option<Taps> {
        let mut x0 = [0i64; WINDOW];
        let (mut low, mut high) = ([0f32; WINDOW], [0f32; WINDOW]);
        for a in 0..WINDOW {
            let s = align_corners_round_trip(x + (a as i32 - RADIUS) as f32, size);
            let f = s.floor();
            x0[a] = f as i32 as i64;
            high[a] = s - f;
            low[a] = 1.0 - high[a];
        }
        let lo = *x0.iter().min()?;
        let span = (*x0.iter().max()? + 2 - lo) as usize;
        (span <= TABLE).then(|| Taps {
            lo,
            span,
            index: x0.map(|v| (v - lo) as usize),
            low,
            high,
        })
    }

    /// The grid points `lo..lo + span` that lie inside `0..size`, as a range.
    fn inside(&self, size: usize) -> (usize, usize) {
        let start = self.lo.clamp(0, size as i64) as usize;
        let end = (self.lo + self.span as i64).clamp(0, size as i64) as usize;
        (start, end.max(start))
    }
}

/// The all-pairs values `⟨query, pooled feature⟩ / 16` of one pixel's query.
trait Dots {
    /// `out[i]` for the consecutive pooled pixels `first..first + out.len()` (numbered across levels).
    fn dots(&self, first: usize, out: &mut [f32]);
}

struct FloatDots<'a, E> {
    isa: IsaToken,
    query: &'a [E],
    features: &'a [E],
}

impl<E: FloatElement> Dots for FloatDots<'_, E> {
    fn dots(&self, first: usize, out: &mut [f32]) {
        let rows = &self.features[first * FEATURES..(first + out.len()) * FEATURES];
        dot_rows(self.isa, self.query, rows, out);
        for o in out {
            *o *= ALL_PAIRS_SCALE;
        }
    }
}

/// u8 codes: `Σ(a − z)(b − z) = Σab − z·Σa − z·Σb + n·z²`, exact in wrapping i32 as in `dot_u8`, with
/// `Σa` once per query and `Σb` from the pyramid's sums. The row dots take the query shifted to
/// `a − 128` (`dot_rows_u8_i8`), so `Σab = Σb·(a − 128) + 128·Σb`.
struct QuantDots<'a> {
    isa: IsaToken,
    shifted: [i8; FEATURES],
    features: &'a [u8],
    sums: &'a [i32],
    /// `128 − z`: the weight of `Σb` once the shift is undone and the zero point applied.
    sum_weight: i32,
    /// `n·z² − z·Σa`.
    base: i32,
    scale: f32,
}

impl<'a> QuantDots<'a> {
    fn new(isa: IsaToken, query: &'a [u8], features: &'a [u8], sums: &'a [i32], q: Quant) -> Self {
        let z = q.zero;
        let sa = query.iter().fold(0i32, |s, &v| s.wrapping_add(v as i32));
        QuantDots {
            isa,
            shifted: std::array::from_fn(|i| (query[i] ^ 0x80) as i8),
            features,
            sums,
            sum_weight: 128 - z,
            base: (FEATURES as i32)
                .wrapping_mul(z)
                .wrapping_mul(z)
                .wrapping_sub(z.wrapping_mul(sa)),
            scale: q.scale * q.scale,
        }
    }
}

impl Dots for QuantDots<'_> {
    fn dots(&self, first: usize, out: &mut [f32]) {
        let mut raw = [0i32; TABLE];
        let raw = &mut raw[..out.len()];
        let rows = &self.features[first * FEATURES..(first + out.len()) * FEATURES];
        dot_rows_u8_i8(self.isa, &self.shifted, rows, raw);
        for ((o, &shifted_ab), &sb) in out.iter_mut().zip(&*raw).zip(&self.sums[first..]) {
            let d = shifted_ab
                .wrapping_add(self.base)
                .wrapping_add(self.sum_weight.wrapping_mul(sb));
            *o = d as f32 * self.scale * ALL_PAIRS_SCALE;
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kernels::noise;

    /// The grouped lookup against the reference computation of every pixel and level: a grid whose
    /// pixel count is not a whole number of groups, windows inside, across the border and far
    /// outside, and non-finite coordinates (which take the reference path inside a group). Looked up
    /// in bands that do not start on a group boundary, the same values bit for bit.
    #[test]
    fn grouped_lookup_matches_the_reference_per_pixel() {
        let (h, w) = (11, 13);
        let n = h * w;
        let mut features = noise(1, features_len(h, w));
        let (columns, rows) = (noise(2, n * w), noise(3, n * h));
        let q = PyramidQuant {
            features: Quant::IDENTITY,
            lookup: [[Quant::IDENTITY; 2]; LEVELS],
        };
        let pyramid = build(h, w, &mut features, &columns, &rows, &mut [], q);
        let f1 = noise(4, n * FEATURES);
        let shift = noise(5, 2 * n);
        let mut coords: Vec<f32> = (0..2 * n)
            .map(|k| {
                let grid = if k % 2 == 0 { (k / 2) % w } else { (k / 2) / w };
                grid as f32 + 3.0 * shift[k]
            })
            .collect();
        coords[10] = f32::NAN;
        coords[35] = f32::INFINITY;
        coords[60] = -40.0;
        coords[62] = 1e6;
        for isa in IsaToken::available() {
            let mut out = vec![0f32; n * LOOKUP_CHANNELS];
            pyramid.lookup(isa, &f1, &coords, 0..n, &mut out);
            let mut band = vec![0f32; 30 * LOOKUP_CHANNELS];
            for start in (0..n).step_by(30) {
                let pixels = start..(start + 30).min(n);
                pyramid.lookup(isa, &f1, &coords, pixels.clone(), &mut band);
                let whole = &out[pixels.start * LOOKUP_CHANNELS..pixels.end * LOOKUP_CHANNELS];
                let same = whole
                    .iter()
                    .zip(&band)
                    .all(|(a, b)| a.to_bits() == b.to_bits());
                assert!(same, "{isa}: band {pixels:?}");
            }
            let mut reference = [0f32; LOOKUP_CHANNELS];
            for p in 0..n {
                let mut at = 0;
                for (l, &(hl, wl)) in pyramid.sizes.iter().enumerate() {
                    let scale = (1u32 << l) as f32;
                    let (x, y) = (coords[2 * p] / scale, coords[2 * p + 1] / scale);
                    let level = &mut reference[l * 2 * WINDOW * WINDOW..][..2 * WINDOW * WINDOW];
                    pyramid.level_generic(isa, p, query(&f1, p), l, x, y, at, level);
                    at += hl * wl;
                }
                let got = &out[p * LOOKUP_CHANNELS..][..LOOKUP_CHANNELS];
                for (k, (&a, &b)) in got.iter().zip(&reference).enumerate() {
                    let same =
                        (a.is_nan() && b.is_nan()) || (a - b).abs() <= 1e-5 * (1.0 + b.abs());
                    assert!(same, "{isa}: pixel {p}, channel {k}: {a} vs {b}");
                }
            }
        }
    }

    /// A strip pooled where it is read holds the values of a pyramid pooled level by level, with floor
    /// sizes (odd lengths drop their last value at each level).
    #[test]
    fn pooled_strips_match_a_stored_pyramid() {
        for len in [13, 16, 23] {
            let strip = noise(6, len);
            let mut level = strip.clone();
            for l in 0..LEVELS {
                for start in 0..level.len() {
                    let end = level.len().min(start + TABLE);
                    let got = pooled_strip(&strip, l, start..end);
                    for (j, (a, b)) in got.iter().zip(&level[start..end]).enumerate() {
                        assert_eq!(a.to_bits(), b.to_bits(), "{len}, {l}, {start}+{j}");
                    }
                }
                level = level.chunks_exact(2).map(|p| (p[0] + p[1]) * 0.5).collect();
            }
        }
    }
}

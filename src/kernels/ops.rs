//! Memory-bound element-wise kernels, normalisation and pooling over channels-last views, generic over
//! the stored element: values are decoded with the source view's quantization, computed in f32 and
//! encoded with the destination's. They are plain loops the compiler vectorises; the compute-bound
//! kernels are in `conv` and `dot`.

use super::element::{Element, Quant};
use super::fastmath;
use super::isa::{Halves, IsaToken};
use super::layout::Layout;
use rayon::prelude::*;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Activation {
    Relu,
    Sigmoid,
}

/// `isa.vectorised(work)` for float elements (pass an `#[inline(always)]` closure). Int8 loops read
/// code tables, which the vector copies turn into gathers, slower than the scalar loads: they run
/// as compiled.
#[inline(always)]
pub fn vectorised<T: Element, R>(isa: IsaToken, work: impl FnOnce(Halves) -> R) -> R {
    if T::CODES.is_some() {
        work(Halves::INTEGER)
    } else {
        isa.vectorised(work)
    }
}

/// Applies `f(pixel index, channels, halves)` to the channel range of every pixel, rows in parallel,
/// each row in the ISA's vector copy for float elements (see `vectorised`; pass an
/// `#[inline(always)]` closure).
pub fn for_each_pixel<T: Element>(
    isa: IsaToken,
    data: &mut [T],
    l: Layout,
    f: impl Fn(usize, &mut [T], Halves) + Sync,
) {
    let row = l.w * l.stride;
    data[..l.span()]
        .par_chunks_mut(row)
        .enumerate()
        .for_each(|(y, r)| {
            vectorised::<T, _>(
                isa,
                #[inline(always)]
                |halves| {
                    for (x, px) in r.chunks_exact_mut(l.stride).enumerate() {
                        f(y * l.w + x, &mut px[l.offset..l.offset + l.c], halves);
                    }
                },
            )
        });
}

/// A unary function of stored values, from view quantization `from` to `to`. For int8 it is a
/// 256-entry table built once per call (exact: the table holds what the direct computation gives).
/// Generic over the function so that the float loops inline and vectorise it; which of the two
/// ways `apply_in_place` takes is a constant of the element type, so no branch is left in those
/// loops.
pub struct Unary<T, F> {
    from: Quant,
    to: Quant,
    f: F,
    table: [T; 256],
}

impl<T: Element, F: Fn(f32) -> f32> Unary<T, F> {
    pub fn new(from: Quant, to: Quant, f: F) -> Unary<T, F> {
        let table = T::CODES.map_or([T::default(); 256], |codes| {
            codes.map(|code| T::encode(f(code.decode(from)), to))
        });
        Unary { from, to, f, table }
    }

    /// `v ← f(v)` for each stored value; floats a block at a time, decoded, mapped and encoded as
    /// three loops (what vectorises), converting as `halves` says.
    #[inline(always)]
    pub fn apply_in_place(&self, data: &mut [T], halves: Halves) {
        if T::CODES.is_some() {
            data.iter_mut().for_each(|v| *v = self.table[v.code()]);
            return;
        }
        for block in data.chunks_mut(64) {
            let values = &mut [0f32; 64][..block.len()];
            T::decode_slice(block, self.from, values, halves);
            values.iter_mut().for_each(|x| *x = (self.f)(*x));
            T::encode_slice(values, self.to, block, halves);
        }
    }
}

/// `f(real value)` of stored values with quantization `from`, as a real; tabulated for int8 codes
/// (chosen by the element type, as in `Unary`).
pub struct RealMap<T, F> {
    from: Quant,
    f: F,
    table: [f32; 256],
    _element: std::marker::PhantomData<T>,
}

impl<T: Element, F: Fn(f32) -> f32> RealMap<T, F> {
    pub fn new(from: Quant, f: F) -> RealMap<T, F> {
        let table = T::CODES.map_or([0.0; 256], |codes| codes.map(|c| f(c.decode(from))));
        RealMap {
            from,
            f,
            table,
            _element: std::marker::PhantomData,
        }
    }

    /// `dst[i] = f(src[i])` over the shorter of the two, converting as `halves` says.
    #[inline(always)]
    pub fn apply_to(&self, src: &[T], dst: &mut [f32], halves: Halves) {
        if T::CODES.is_some() {
            for (d, v) in dst.iter_mut().zip(src) {
                *d = self.table[v.code()];
            }
        } else {
            T::decode_slice(src, self.from, dst, halves);
            dst.iter_mut().for_each(|x| *x = (self.f)(*x));
        }
    }
}

/// `data ← act(data)` on the channel range `l`, re-encoded with `to` (the activation's output range).
pub fn activate<T: Element>(isa: IsaToken, data: &mut [T], l: Layout, act: Activation, to: Quant) {
    match act {
        Activation::Relu => map_in_place(isa, data, l, to, |v: f32| v.max(0.0)),
        Activation::Sigmoid => map_in_place(isa, data, l, to, fastmath::sigmoid),
    }
}

/// `data ← f(data)` on the channel range `l`; generic over `f` so that float loops inline it.
fn map_in_place<T: Element>(
    isa: IsaToken,
    data: &mut [T],
    l: Layout,
    to: Quant,
    f: impl Fn(f32) -> f32 + Sync,
) {
    let unary = Unary::new(l.q, to, f);
    for_each_pixel(
        isa,
        data,
        l,
        #[inline(always)]
        |_, px, halves| unary.apply_in_place(px, halves),
    );
}

/// `dst = src` channel range by channel range (both views the same size and quantization).
pub fn copy<T: Element>(src: &[T], sl: Layout, dst: &mut [T], dl: Layout) {
    assert_eq!((sl.h, sl.w, sl.c), (dl.h, dl.w, dl.c));
    assert_eq!(sl.q, dl.q, "copy between differently quantized views");
    let row = dl.w * dl.stride;
    dst[..dl.span()]
        .par_chunks_mut(row)
        .enumerate()
        .for_each(|(y, r)| {
            for x in 0..dl.w {
                let s = sl.at(y, x);
                let d = x * dl.stride + dl.offset;
                r[d..d + dl.c].copy_from_slice(&src[s..s + sl.c]);
            }
        });
}

/// `acc = relu(acc + add)`, the residual join of the encoders' blocks (dense views of one size); the
/// result is encoded with `to`. For int8 the result of every pair of codes is tabulated first (64 KiB,
/// on the stack: a frame allocates nothing).
pub fn add_relu<T: Element>(
    isa: IsaToken,
    acc: &mut [T],
    al: Layout,
    add: &[T],
    bl: Layout,
    to: Quant,
) {
    assert!(al.is_dense() && bl.is_dense() && al.span() == bl.span());
    let join = |x: T, y: T| T::encode((x.decode(al.q) + y.decode(bl.q)).max(0.0), to);
    let pairs = acc[..al.span()]
        .par_chunks_mut(4096)
        .zip(add[..bl.span()].par_chunks(4096));
    match T::CODES {
        Some(codes) => {
            let mut table = [0u8; 256 * 256];
            for (i, t) in table.iter_mut().enumerate() {
                *t = join(codes[i / 256], codes[i % 256]).code() as u8;
            }
            pairs.for_each(|(a, b)| {
                for (x, y) in a.iter_mut().zip(b) {
                    *x = codes[table[x.code() * 256 + y.code()] as usize];
                }
            });
        }
        // As in `normalise`: decoding, adding and encoding as separate loops over blocks.
        None => pairs.for_each(|(a, b)| {
            isa.vectorised(
                #[inline(always)]
                |halves| {
                    for (a, b) in a.chunks_mut(64).zip(b.chunks(64)) {
                        let (mut x, mut y) = ([0f32; 64], [0f32; 64]);
                        T::decode_slice(a, al.q, &mut x, halves);
                        T::decode_slice(b, bl.q, &mut y, halves);
                        for (x, y) in x.iter_mut().zip(&y) {
                            *x = (*x + y).max(0.0);
                        }
                        T::encode_slice(&x, to, a, halves);
                    }
                },
            )
        }),
    }
}

/// Instance normalisation (per channel over all pixels, biased variance, no affine), optionally followed
/// by ReLU, in place on a dense view whose channel `c` is stored with quantization `from[c]`, encoded
/// with `to`. Statistics are accumulated in f64 over a fixed split of the pixels, or exactly as
/// integers for int8 codes, so the result does not depend on the thread count; for int8 each
/// channel's mapping of its 256 codes is tabulated.
pub fn instance_norm<T: Element>(
    isa: IsaToken,
    data: &mut [T],
    l: Layout,
    from: &[Quant],
    eps: f32,
    relu: bool,
    to: Quant,
) {
    let mut moments = Moments::new(l);
    moments.add(isa, &data[..l.span()], 0);
    normalise(isa, data, l, from, &moments.stats::<T>(from, eps), relu, to);
}

/// What an instance norm subtracts and multiplies by, per channel.
pub struct NormStats {
    means: [f32; MAX_NORM_CHANNELS],
    inv_stds: [f32; MAX_NORM_CHANNELS],
}

/// The second half of `instance_norm`: normalises a dense view (a whole tensor, or a band of its
/// pixels) with statistics already taken.
pub fn normalise<T: Element>(
    isa: IsaToken,
    data: &mut [T],
    l: Layout,
    from: &[Quant],
    stats: &NormStats,
    relu: bool,
    to: Quant,
) {
    assert!(l.is_dense() && l.c <= MAX_NORM_CHANNELS && from.len() == l.c);
    let (means, inv_stds) = (&stats.means[..l.c], &stats.inv_stds[..l.c]);
    let normalise = |x: f32, mean: f32, inv_std: f32| {
        let n = (x - mean) * inv_std;
        if relu {
            n.max(0.0)
        } else {
            n
        }
    };
    match T::CODES {
        Some(codes) => {
            let mut table = [0u8; MAX_NORM_CHANNELS * 256];
            for (i, t) in table[..l.c * 256].iter_mut().enumerate() {
                let c = i / 256;
                let n = normalise(codes[i % 256].decode(from[c]), means[c], inv_stds[c]);
                *t = T::encode(n, to).code() as u8;
            }
            for_each_pixel(
                isa,
                data,
                l,
                #[inline(always)]
                |_, px, _| {
                    for (c, v) in px.iter_mut().enumerate() {
                        *v = codes[table[c * 256 + v.code()] as usize];
                    }
                },
            );
        }
        // Decoding, normalising and encoding as three loops is what vectorises (f16's conversions
        // inside one loop kept it scalar), 16 channels at a time in registers (float decoding
        // ignores the quantization).
        None => for_each_pixel(
            isa,
            data,
            l,
            #[inline(always)]
            |_, px, halves| {
                let stats = means.chunks(16).zip(inv_stds.chunks(16));
                for (px, (means, inv_stds)) in px.chunks_mut(16).zip(stats) {
                    let mut values = [0f32; 16];
                    T::decode_slice(px, Quant::IDENTITY, &mut values, halves);
                    for ((x, &mean), &inv_std) in values.iter_mut().zip(means).zip(inv_stds) {
                        *x = normalise(*x, mean, inv_std);
                    }
                    T::encode_slice(&values, to, px, halves);
                }
            },
        ),
    }
}

/// Pixel bands of the statistics: a fixed number, so that the f64 partial sums, and with them the
/// result, do not depend on the thread count.
const MOMENT_BANDS: usize = 16;

/// Per-channel sums and sums of squares of the real values of a dense tensor, per band of pixels
/// (`MOMENT_BANDS` of them) in pixel order, then the bands' sums in band order; int8 codes' exact
/// integer moments are shifted and scaled to (code − z)·s once, at the end. The tensor may be given
/// whole or a run of pixels at a time, in order: the sums are the same.
pub struct Moments {
    c: usize,
    pixels: usize,
    band_pixels: usize,
    partial: [[[f64; MAX_NORM_CHANNELS]; 2]; MOMENT_BANDS],
}

impl Moments {
    /// Empty moments of a tensor of layout `l`.
    pub fn new(l: Layout) -> Moments {
        assert!(l.is_dense() && l.c <= MAX_NORM_CHANNELS);
        Moments {
            c: l.c,
            pixels: l.pixels(),
            band_pixels: l.pixels().div_ceil(MOMENT_BANDS).max(1),
            partial: [[[0f64; MAX_NORM_CHANNELS]; 2]; MOMENT_BANDS],
        }
    }

    /// Adds the tensor's pixels from `first` on, held densely in `data`, to the sums of the pixel
    /// bands they fall in, those bands in parallel (as stored: int8 codes, or float values; `stats`
    /// applies the channels' quantizations).
    pub fn add<T: Element>(&mut self, isa: IsaToken, data: &[T], first: usize) {
        let c = self.c;
        let end = first + data.len() / c;
        assert!(data.len().is_multiple_of(c) && end <= self.pixels);
        let band_pixels = self.band_pixels;
        self.partial
            .par_iter_mut()
            .enumerate()
            .for_each(|(band, sums)| {
                let start = (band * band_pixels).max(first);
                let stop = ((band + 1) * band_pixels).min(end);
                if start < stop {
                    let values = &data[(start - first) * c..(stop - first) * c];
                    isa.vectorised(
                        #[inline(always)]
                        |halves| band_sums(values, c, sums, halves),
                    )
                }
            });
    }

    /// The statistics of the whole tensor (every pixel added, as `T` with channel quantizations `q`).
    pub fn stats<T: Element>(&self, q: &[Quant], eps: f32) -> NormStats {
        let c = self.c;
        let (mut sum, mut sq) = ([0f64; MAX_NORM_CHANNELS], [0f64; MAX_NORM_CHANNELS]);
        for [s1, s2] in &self.partial {
            for k in 0..c {
                sum[k] += s1[k];
                sq[k] += s2[k];
            }
        }
        let count = self.pixels as f64;
        if T::CODES.is_some() {
            for k in 0..c {
                let (z, s) = (q[k].zero as f64, q[k].scale as f64);
                let (a, b) = (sum[k], sq[k]);
                sum[k] = (a - z * count) * s;
                sq[k] = (b - 2.0 * z * a + z * z * count) * s * s;
            }
        }
        let mut stats = NormStats {
            means: [0f32; MAX_NORM_CHANNELS],
            inv_stds: [0f32; MAX_NORM_CHANNELS],
        };
        for k in 0..c {
            let m = sum[k] / count;
            let var = (sq[k] / count - m * m).max(0.0);
            stats.means[k] = m as f32;
            stats.inv_stds[k] = (1.0 / (var + eps as f64).sqrt()) as f32;
        }
        stats
    }
}

/// One band's sums: of int8 codes as exact integers (held in f64, exact below 2^53), of other types
/// of the decoded values in f64, in pixel order.
#[inline(always)]
fn band_sums<T: Element>(
    band: &[T],
    c: usize,
    [sum, sq]: &mut [[f64; MAX_NORM_CHANNELS]; 2],
    halves: Halves,
) {
    let (sum, sq) = (&mut sum[..c], &mut sq[..c]);
    if T::CODES.is_some() {
        // The inner sums run in u32, which `BLOCK` pixels of squares (at most 255² each) cannot
        // overflow: u32 lanes are what the loop vectorises.
        const BLOCK: usize = 1 << 16;
        for block in band.chunks(BLOCK * c) {
            let (mut b1, mut b2) = ([0u32; MAX_NORM_CHANNELS], [0u32; MAX_NORM_CHANNELS]);
            for px in block.chunks_exact(c) {
                for ((v, a1), a2) in px.iter().zip(&mut b1[..c]).zip(&mut b2[..c]) {
                    let v = v.code() as u32;
                    *a1 += v;
                    *a2 += v * v;
                }
            }
            for j in 0..c {
                sum[j] += b1[j] as f64;
                sq[j] += b2[j] as f64;
            }
        }
    } else {
        let values = &mut [0f32; MAX_NORM_CHANNELS][..c];
        for px in band.chunks_exact(c) {
            T::decode_slice(px, Quant::IDENTITY, values, halves);
            for ((&v, s1), s2) in values.iter().zip(&mut *sum).zip(&mut *sq) {
                let v = v as f64;
                *s1 += v;
                *s2 += v * v;
            }
        }
    }
}

pub const MAX_NORM_CHANNELS: usize = 256;

/// 2×2 average pooling with stride 2 and floor sizes (an odd trailing row or column is dropped).
pub fn avg_pool2<T: Element>(src: &[T], sl: Layout, dst: &mut [T], dl: Layout) {
    assert_eq!((dl.h, dl.w, dl.c), (sl.h / 2, sl.w / 2, sl.c));
    let row = dl.w * dl.stride;
    dst[..dl.span()]
        .par_chunks_mut(row)
        .enumerate()
        .for_each(|(y, r)| {
            for x in 0..dl.w {
                let (a, b) = (sl.at(2 * y, 2 * x), sl.at(2 * y, 2 * x + 1));
                let (c, d) = (sl.at(2 * y + 1, 2 * x), sl.at(2 * y + 1, 2 * x + 1));
                let o = x * dl.stride + dl.offset;
                for k in 0..dl.c {
                    let v = |i: usize| src[i + k].decode(sl.q);
                    r[o + k] = T::encode((v(a) + v(b) + v(c) + v(d)) * 0.25, dl.q);
                }
            }
        });
}

/// Which axis a strip mean averages away.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Strip {
    /// `dst[x] = mean_y src[y, x]`: one channel vector per column (`dst` is `w × c`).
    OverRows,
    /// `dst[y] = mean_x src[y, x]`: one channel vector per row (`dst` is `h × c`).
    OverColumns,
}

/// Average pooling with the full extent of one axis as the kernel (the strip pooling of CSC), in f32
/// (the pooled keys are repacked as weights).
pub fn strip_mean<T: Element>(src: &[T], sl: Layout, dst: &mut [f32], strip: Strip) {
    let (kept, pooled) = match strip {
        Strip::OverRows => (sl.w, sl.h),
        Strip::OverColumns => (sl.h, sl.w),
    };
    dst[..kept * sl.c]
        .par_chunks_mut(sl.c)
        .enumerate()
        .for_each(|(j, out)| {
            out.fill(0.0);
            for i in 0..pooled {
                let s = match strip {
                    Strip::OverRows => sl.at(i, j),
                    Strip::OverColumns => sl.at(j, i),
                };
                out.iter_mut()
                    .zip(&src[s..s + sl.c])
                    .for_each(|(o, v)| *o += v.decode(sl.q));
            }
            out.iter_mut().for_each(|o| *o /= pooled as f32);
        });
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kernels::noise;

    /// The statistics over one sequential pass of every pixel, in f64 for floats and in u64 for codes.
    fn plain_moments<T: Element>(data: &[T], l: Layout, q: &[Quant], eps: f32) -> Vec<(f32, f32)> {
        let n = l.pixels() as f64;
        (0..l.c)
            .map(|c| {
                let values = data[..l.span()].iter().skip(c).step_by(l.c);
                let (sum, sq) = if T::CODES.is_some() {
                    let (a, b) = values.fold((0u64, 0u64), |(a, b), v| {
                        let v = v.code() as u64;
                        (a + v, b + v * v)
                    });
                    let (a, b, z, s) = (a as f64, b as f64, q[c].zero as f64, q[c].scale as f64);
                    ((a - z * n) * s, (b - 2.0 * z * a + z * z * n) * s * s)
                } else {
                    values.fold((0f64, 0f64), |(a, b), v| {
                        let v = v.decode(q[c]) as f64;
                        (a + v, b + v * v)
                    })
                };
                let mean = sum / n;
                let var = (sq / n - mean * mean).max(0.0);
                (mean as f32, (1.0 / (var + eps as f64).sqrt()) as f32)
            })
            .collect()
    }

    /// Pixel counts that are not a whole number of bands, vector-wide and odd channel counts, on every
    /// ISA's copy: floats within rounding of the plain pass's statistics, codes exactly as the plain
    /// pass maps them, and the same bits on one thread as on several.
    #[test]
    fn instance_norm_matches_one_plain_pass_on_every_isa_and_thread_count() {
        let one_thread = rayon::ThreadPoolBuilder::new()
            .num_threads(1)
            .build()
            .unwrap();
        for (seed, (h, w, c)) in [(37, 23, 32), (5, 3, 5), (1, 1, 16), (130, 129, 16)]
            .into_iter()
            .enumerate()
        {
            let l = Layout::dense(h, w, c);
            let values: Vec<f32> = noise(seed as u64, l.span())
                .iter()
                .map(|v| 3.0 * v + 0.5)
                .collect();
            let from: Vec<Quant> = (0..c)
                .map(|k| Quant {
                    scale: 0.02 + 0.001 * k as f32,
                    zero: 40 + k as i32,
                })
                .collect();
            let codes: Vec<u8> = values
                .iter()
                .zip(from.iter().cycle())
                .map(|(&v, &q)| u8::encode(v, q))
                .collect();
            let to = Quant {
                scale: 0.03,
                zero: 70,
            };
            for isa in IsaToken::available() {
                for relu in [false, true] {
                    let mut floats = values.clone();
                    instance_norm(
                        isa,
                        &mut floats,
                        l,
                        &vec![Quant::IDENTITY; c],
                        1e-5,
                        relu,
                        Quant::IDENTITY,
                    );
                    let stats = plain_moments(&values, l, &vec![Quant::IDENTITY; c], 1e-5);
                    for (i, (&got, &v)) in floats.iter().zip(&values).enumerate() {
                        let (mean, inv_std) = stats[i % c];
                        let want = (v - mean) * inv_std;
                        let want = if relu { want.max(0.0) } else { want };
                        assert!(
                            (got - want).abs() <= 1e-5 * (1.0 + want.abs()),
                            "{got} vs {want}"
                        );
                    }
                    let mut alone = values.clone();
                    one_thread.install(|| {
                        instance_norm(
                            isa,
                            &mut alone,
                            l,
                            &vec![Quant::IDENTITY; c],
                            1e-5,
                            relu,
                            Quant::IDENTITY,
                        )
                    });
                    assert!(alone
                        .iter()
                        .zip(&floats)
                        .all(|(a, b)| a.to_bits() == b.to_bits()));

                    let mut quantized = codes.clone();
                    instance_norm(isa, &mut quantized, l, &from, 1e-5, relu, to);
                    let stats = plain_moments(&codes, l, &from, 1e-5);
                    for (i, (&got, &code)) in quantized.iter().zip(&codes).enumerate() {
                        let (mean, inv_std) = stats[i % c];
                        let n = (code.decode(from[i % c]) - mean) * inv_std;
                        assert_eq!(got, u8::encode(if relu { n.max(0.0) } else { n }, to));
                    }
                }
            }
        }
    }
}

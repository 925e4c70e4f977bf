//! Memory-bound element-wise kernels, normalisation and pooling over channels-last views, generic over
//! the stored element: values are decoded with the source view's quantization, computed in f32 and
//! encoded with the destination's. They are plain loops the compiler vectorises; the compute-bound
//! kernels are in `conv` and `dot`.

use super::element::{Element, Quant};
use super::fastmath;
use super::layout::Layout;
use rayon::prelude::*;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Activation {
    Relu,
    Sigmoid,
}

/// Applies `f(pixel index, channels)` to the channel range of every pixel, rows in parallel.
pub fn for_each_pixel<T: Element>(data: &mut [T], l: Layout, f: impl Fn(usize, &mut [T]) + Sync) {
    let row = l.w * l.stride;
    data[..l.span()]
        .par_chunks_mut(row)
        .enumerate()
        .for_each(|(y, r)| {
            for (x, px) in r.chunks_exact_mut(l.stride).enumerate() {
                f(y * l.w + x, &mut px[l.offset..l.offset + l.c]);
            }
        });
}

/// A unary function of stored values, from view quantization `from` to `to`. For int8 it is a
/// 256-entry table built once per call (exact: the table holds what the direct computation gives).
/// Generic over the function so that the float loops inline and vectorise it.
pub enum Unary<T, F> {
    Direct(Quant, Quant, F),
    Table([T; 256]),
}

impl<T: Element, F: Fn(f32) -> f32> Unary<T, F> {
    pub fn new(from: Quant, to: Quant, f: F) -> Unary<T, F> {
        match T::CODES {
            Some(codes) => {
                let mut table = [T::default(); 256];
                for (slot, code) in table.iter_mut().zip(codes) {
                    *slot = T::encode(f(code.decode(from)), to);
                }
                Unary::Table(table)
            }
            None => Unary::Direct(from, to, f),
        }
    }

    #[inline(always)]
    pub fn apply(&self, v: T) -> T {
        match self {
            Unary::Direct(from, to, f) => T::encode(f(v.decode(*from)), *to),
            Unary::Table(table) => table[v.code()],
        }
    }
}

/// `f(real value)` of stored values with quantization `from`, as a real; tabulated for int8 codes.
pub struct RealMap<T, F> {
    from: Quant,
    f: F,
    table: Option<[f32; 256]>,
    _element: std::marker::PhantomData<T>,
}

impl<T: Element, F: Fn(f32) -> f32> RealMap<T, F> {
    pub fn new(from: Quant, f: F) -> RealMap<T, F> {
        let table = T::CODES.map(|codes| codes.map(|c| f(c.decode(from))));
        RealMap {
            from,
            f,
            table,
            _element: std::marker::PhantomData,
        }
    }

    #[inline(always)]
    pub fn apply(&self, v: T) -> f32 {
        match &self.table {
            Some(table) => table[v.code()],
            None => (self.f)(v.decode(self.from)),
        }
    }
}

/// `data ← act(data)` on the channel range `l`, re-encoded with `to` (the activation's output range).
pub fn activate<T: Element>(data: &mut [T], l: Layout, act: Activation, to: Quant) {
    match act {
        Activation::Relu => map_in_place(data, l, to, |v: f32| v.max(0.0)),
        Activation::Sigmoid => map_in_place(data, l, to, fastmath::sigmoid),
    }
}

/// `data ← f(data)` on the channel range `l`; generic over `f` so that float loops inline it.
fn map_in_place<T: Element>(data: &mut [T], l: Layout, to: Quant, f: impl Fn(f32) -> f32 + Sync) {
    let unary = Unary::new(l.q, to, f);
    for_each_pixel(data, l, |_, px| {
        px.iter_mut().for_each(|v| *v = unary.apply(*v))
    });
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
pub fn add_relu<T: Element>(acc: &mut [T], al: Layout, add: &[T], bl: Layout, to: Quant) {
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
        None => pairs.for_each(|(a, b)| a.iter_mut().zip(b).for_each(|(x, y)| *x = join(*x, *y))),
    }
}

/// Instance normalisation (per channel over all pixels, biased variance, no affine), optionally followed
/// by ReLU, in place on a dense view whose channel `c` is stored with quantization `from[c]`, encoded
/// with `to`. Statistics are accumulated in pixel order per
/// group of channels — in f64, or exactly as integers for int8 codes — so the result does not depend on
/// the thread count; for int8 each channel's mapping of its 256 codes is tabulated.
pub fn instance_norm<T: Element>(
    data: &mut [T],
    l: Layout,
    from: &[Quant],
    eps: f32,
    relu: bool,
    to: Quant,
) {
    assert!(l.is_dense() && l.c <= MAX_NORM_CHANNELS && from.len() == l.c);
    const GROUP: usize = 16;
    let mut stats = [0f32; 2 * MAX_NORM_CHANNELS];
    {
        let view: &[T] = data;
        stats[..2 * l.c]
            .par_chunks_mut(2 * GROUP)
            .enumerate()
            .for_each(|(g, out)| {
                let c0 = g * GROUP;
                let n = out.len() / 2;
                let (sum, sq) = channel_sums(&view[..l.span()], l, &from[c0..c0 + n], c0);
                let count = l.pixels() as f64;
                for j in 0..n {
                    let mean = sum[j] / count;
                    let var = (sq[j] / count - mean * mean).max(0.0);
                    out[2 * j] = mean as f32;
                    out[2 * j + 1] = (1.0 / (var + eps as f64).sqrt()) as f32;
                }
            });
    }
    let stats = &stats[..2 * l.c];
    let normalise = |v: T, q: Quant, s: &[f32]| {
        let n = (v.decode(q) - s[0]) * s[1];
        T::encode(if relu { n.max(0.0) } else { n }, to)
    };
    match T::CODES {
        Some(codes) => {
            let mut table = [0u8; MAX_NORM_CHANNELS * 256];
            for (i, t) in table[..l.c * 256].iter_mut().enumerate() {
                let c = i / 256;
                *t = normalise(codes[i % 256], from[c], &stats[2 * c..2 * c + 2]).code() as u8;
            }
            for_each_pixel(data, l, |_, px| {
                for (c, v) in px.iter_mut().enumerate() {
                    *v = codes[table[c * 256 + v.code()] as usize];
                }
            });
        }
        None => for_each_pixel(data, l, |_, px| {
            for ((v, s), q) in px.iter_mut().zip(stats.chunks_exact(2)).zip(from) {
                *v = normalise(*v, *q, s);
            }
        }),
    }
}

/// Per-channel sums and sums of squares of the real values of channels `c0 .. c0 + q.len()` (stored
/// with quantizations `q`).
fn channel_sums<T: Element>(
    data: &[T],
    l: Layout,
    q: &[Quant],
    c0: usize,
) -> ([f64; 16], [f64; 16]) {
    let n = q.len();
    let (mut sum, mut sq) = ([0f64; 16], [0f64; 16]);
    if T::CODES.is_some() {
        // Exact integer moments of the codes, then shifted and scaled: (c − z)·s. The inner sums run
        // in u32, which `BLOCK` pixels of squares (at most 255² each) cannot overflow, and are carried
        // into u64 once per block: u32 lanes are what the loop vectorises.
        const BLOCK: usize = 1 << 16;
        let (mut s1, mut s2) = ([0u64; 16], [0u64; 16]);
        for block in data.chunks(BLOCK * l.c) {
            let (mut b1, mut b2) = ([0u32; 16], [0u32; 16]);
            for px in block.chunks_exact(l.c) {
                for ((c, a1), a2) in px[c0..c0 + n].iter().zip(&mut b1).zip(&mut b2) {
                    let c = c.code() as u32;
                    *a1 += c;
                    *a2 += c * c;
                }
            }
            for j in 0..n {
                s1[j] += b1[j] as u64;
                s2[j] += b2[j] as u64;
            }
        }
        let count = l.pixels() as f64;
        for j in 0..n {
            let (z, s) = (q[j].zero as f64, q[j].scale as f64);
            let (a, b) = (s1[j] as f64, s2[j] as f64);
            sum[j] = (a - z * count) * s;
            sq[j] = (b - 2.0 * z * a + z * z * count) * s * s;
        }
    } else {
        for px in data.chunks_exact(l.c) {
            for j in 0..n {
                let v = px[c0 + j].decode(q[j]) as f64;
                sum[j] += v;
                sq[j] += v * v;
            }
        }
    }
    (sum, sq)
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

/// 1-D average pooling by 2 with floor length along each row of a `rows × len` matrix (one
/// quantization for source and destination).
pub fn pool_pairs<T: Element>(src: &[T], rows: usize, len: usize, dst: &mut [T], q: Quant) {
    let half = len / 2;
    dst[..rows * half]
        .par_chunks_mut(half.max(1))
        .enumerate()
        .for_each(|(r, out)| {
            let s = &src[r * len..r * len + len];
            for (i, o) in out.iter_mut().enumerate() {
                *o = T::encode((s[2 * i].decode(q) + s[2 * i + 1].decode(q)) * 0.5, q);
            }
        });
}

//! Memory-bound element-wise kernels, normalisation and pooling over channels-last views. They are plain
//! loops the compiler vectorises; the compute-bound kernels are in `conv` and `dot`.

use super::layout::Layout;
use rayon::prelude::*;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Activation {
    Relu,
    Tanh,
    Sigmoid,
}

impl Activation {
    #[inline]
    pub fn apply(self, v: f32) -> f32 {
        match self {
            Activation::Relu => v.max(0.0),
            Activation::Tanh => v.tanh(),
            Activation::Sigmoid => 1.0 / (1.0 + (-v).exp()),
        }
    }
}

/// Applies `f(pixel index, channels)` to the channel range of every pixel, rows in parallel.
pub fn for_each_pixel(data: &mut [f32], l: Layout, f: impl Fn(usize, &mut [f32]) + Sync) {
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

pub fn activate(data: &mut [f32], l: Layout, act: Activation) {
    for_each_pixel(data, l, |_, px| {
        px.iter_mut().for_each(|v| *v = act.apply(*v))
    });
}

/// `dst = src` channel range by channel range (both views the same size).
pub fn copy(src: &[f32], sl: Layout, dst: &mut [f32], dl: Layout) {
    assert_eq!((sl.h, sl.w, sl.c), (dl.h, dl.w, dl.c));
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

/// `acc = relu(acc + add)`, the residual join of the encoders' blocks (dense views of one size).
pub fn add_relu(acc: &mut [f32], add: &[f32]) {
    assert_eq!(acc.len(), add.len());
    acc.par_chunks_mut(4096)
        .zip(add.par_chunks(4096))
        .for_each(|(a, b)| {
            for (x, y) in a.iter_mut().zip(b) {
                *x = (*x + *y).max(0.0);
            }
        });
}

/// Instance normalisation (per channel over all pixels, biased variance, no affine), optionally followed
/// by ReLU, in place on a dense view. Statistics are accumulated in f64 per group of channels, in pixel order, so the
/// result does not depend on the thread count.
pub fn instance_norm(data: &mut [f32], l: Layout, eps: f32, relu: bool) {
    assert!(l.is_dense() && l.c <= MAX_NORM_CHANNELS);
    const GROUP: usize = 16;
    let mut stats = [0f32; 2 * MAX_NORM_CHANNELS];
    {
        let view: &[f32] = data;
        stats[..2 * l.c]
            .par_chunks_mut(2 * GROUP)
            .enumerate()
            .for_each(|(g, out)| {
                let c0 = g * GROUP;
                let n = out.len() / 2;
                let mut sum = [0f64; GROUP];
                let mut sq = [0f64; GROUP];
                for px in view[..l.span()].chunks_exact(l.c) {
                    for j in 0..n {
                        let v = px[c0 + j] as f64;
                        sum[j] += v;
                        sq[j] += v * v;
                    }
                }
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
    for_each_pixel(data, l, |_, px| {
        for (v, s) in px.iter_mut().zip(stats.chunks_exact(2)) {
            let n = (*v - s[0]) * s[1];
            *v = if relu { n.max(0.0) } else { n };
        }
    });
}

pub const MAX_NORM_CHANNELS: usize = 256;

/// 2×2 average pooling with stride 2 and floor sizes (an odd trailing row or column is dropped).
pub fn avg_pool2(src: &[f32], sl: Layout, dst: &mut [f32], dl: Layout) {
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
                    r[o + k] = (src[a + k] + src[b + k] + src[c + k] + src[d + k]) * 0.25;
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

/// Average pooling with the full extent of one axis as the kernel (the strip pooling of CSC).
pub fn strip_mean(src: &[f32], sl: Layout, dst: &mut [f32], strip: Strip) {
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
                    .for_each(|(o, v)| *o += v);
            }
            out.iter_mut().for_each(|o| *o /= pooled as f32);
        });
}

/// 1-D average pooling by 2 with floor length along each row of a `rows × len` matrix.
pub fn pool_pairs(src: &[f32], rows: usize, len: usize, dst: &mut [f32]) {
    let half = len / 2;
    dst[..rows * half]
        .par_chunks_mut(half.max(1))
        .enumerate()
        .for_each(|(r, out)| {
            let s = &src[r * len..r * len + len];
            for (i, o) in out.iter_mut().enumerate() {
                *o = (s[2 * i] + s[2 * i + 1]) * 0.5;
            }
        });
}

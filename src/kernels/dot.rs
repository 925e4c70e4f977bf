//! Dot products of feature vectors, the inner loop of the on-the-fly correlation lookup.

use super::element::Quant;
use super::isa::Isa;
use super::microkernel::FloatElement;

/// `Σ a[i]·b[i]`, in f32 whatever the stored type. The scalar version keeps 16 partial sums so its
/// rounding matches the SIMD versions' lane structure closely (not exactly: lanes are combined in a
/// different order).
pub fn dot<T: FloatElement>(isa: Isa, a: &[T], b: &[T]) -> f32 {
    assert_eq!(a.len(), b.len());
    match isa {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: the session selects these paths only after detecting the features (F16C is checked
        // here); lengths are equal.
        Isa::Avx2 if super::microkernel::avx2_usable() => unsafe { x86::dot_avx2(a, b) },
        #[cfg(target_arch = "x86_64")]
        Isa::Avx512 | Isa::Vnni => unsafe { x86::dot_avx512(a, b) },
        _ => dot_scalar(a, b),
    }
}

fn dot_scalar<T: FloatElement>(a: &[T], b: &[T]) -> f32 {
    let q = Quant::IDENTITY;
    let mut lanes = [0f32; 16];
    let chunks = a.len() / 16 * 16;
    for (ca, cb) in a[..chunks]
        .chunks_exact(16)
        .zip(b[..chunks].chunks_exact(16))
    {
        for j in 0..16 {
            lanes[j] += ca[j].decode(q) * cb[j].decode(q);
        }
    }
    let tail: f32 = a[chunks..]
        .iter()
        .zip(&b[chunks..])
        .map(|(x, y)| x.decode(q) * y.decode(q))
        .sum();
    lanes.iter().sum::<f32>() + tail
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use super::{FloatElement, Quant};
    use std::arch::x86_64::*;

    #[target_feature(enable = "avx512f,avx512bw")]
    pub unsafe fn dot_avx512<T: FloatElement>(a: &[T], b: &[T]) -> f32 {
        let n = a.len();
        let (pa, pb) = (a.as_ptr(), b.as_ptr());
        let mut acc = [_mm512_setzero_ps(); 4];
        let mut i = 0;
        while i + 64 <= n {
            for (j, acc_j) in acc.iter_mut().enumerate() {
                let o = i + 16 * j;
                *acc_j = _mm512_fmadd_ps(T::load16(pa.add(o)), T::load16(pb.add(o)), *acc_j);
            }
            i += 64;
        }
        while i + 16 <= n {
            acc[0] = _mm512_fmadd_ps(T::load16(pa.add(i)), T::load16(pb.add(i)), acc[0]);
            i += 16;
        }
        if i < n {
            let mask: __mmask16 = (1u16 << (n - i)) - 1;
            acc[1] = _mm512_fmadd_ps(
                T::load16_masked(pa.add(i), mask),
                T::load16_masked(pb.add(i), mask),
                acc[1],
            );
        }
        let sum = _mm512_add_ps(_mm512_add_ps(acc[0], acc[1]), _mm512_add_ps(acc[2], acc[3]));
        _mm512_reduce_add_ps(sum)
    }

    #[target_feature(enable = "avx2,fma,f16c")]
    pub unsafe fn dot_avx2<T: FloatElement>(a: &[T], b: &[T]) -> f32 {
        let n = a.len();
        let (pa, pb) = (a.as_ptr(), b.as_ptr());
        let mut acc = [_mm256_setzero_ps(); 4];
        let mut i = 0;
        while i + 32 <= n {
            for (j, acc_j) in acc.iter_mut().enumerate() {
                let o = i + 8 * j;
                *acc_j = _mm256_fmadd_ps(T::load8(pa.add(o)), T::load8(pb.add(o)), *acc_j);
            }
            i += 32;
        }
        while i + 8 <= n {
            acc[0] = _mm256_fmadd_ps(T::load8(pa.add(i)), T::load8(pb.add(i)), acc[0]);
            i += 8;
        }
        let sum = _mm256_add_ps(_mm256_add_ps(acc[0], acc[1]), _mm256_add_ps(acc[2], acc[3]));
        let mut lanes = [0f32; 8];
        _mm256_storeu_ps(lanes.as_mut_ptr(), sum);
        let q = Quant::IDENTITY;
        let tail: f32 = (i..n).map(|k| a[k].decode(q) * b[k].decode(q)).sum();
        lanes.iter().sum::<f32>() + tail
    }
}

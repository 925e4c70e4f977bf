//! Dot products of feature vectors, the inner loop of the on-the-fly correlation lookup.

use super::element::Quant;
use super::isa::{Isa, IsaToken};
use super::simd::FloatElement;

/// `Σ a[i]·b[i]`, in f32 whatever the stored type. The scalar version keeps 16 partial sums so its
/// rounding matches the SIMD versions' lane structure closely (not exactly: lanes are combined in a
/// different order).
pub fn dot<T: FloatElement>(isa: IsaToken, a: &[T], b: &[T]) -> f32 {
    assert_eq!(a.len(), b.len());
    match isa.isa() {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: an `IsaToken` is only made for a family the CPU has (AVX2's includes F16C); lengths are equal.
        Isa::Avx2 => unsafe { x86::dot_avx2(a, b) },
        #[cfg(target_arch = "x86_64")]
        // SAFETY: as above: the token proves the CPU has AVX-512; lengths are equal.
        Isa::Avx512 | Isa::Vnni => unsafe { x86::dot_avx512(a, b) },
        _ => dot_scalar(a, b),
    }
}

/// `out[r] = Σ a[i]·rows[r·n + i]` (`n = a.len()`) for the `out.len()` rows stored one after the other:
/// one query against consecutive feature vectors. Rows share the query's loads and the rounding order
/// is each row's own (it may differ from `dot`'s in the last bits).
pub fn dot_rows<T: FloatElement>(isa: IsaToken, a: &[T], rows: &[T], out: &mut [f32]) {
    assert_eq!(
        rows.len(),
        a.len() * out.len(),
        "rows do not match the query"
    );
    match isa.isa() {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: as in `dot`; `rows` holds `out.len()` rows of `a.len()` values.
        Isa::Avx2 => unsafe { x86::dot_rows_avx2(a, rows, out) },
        #[cfg(target_arch = "x86_64")]
        // SAFETY: as above.
        Isa::Avx512 | Isa::Vnni => unsafe { x86::dot_rows_avx512(a, rows, out) },
        _ => {
            for (o, row) in out.iter_mut().zip(rows.chunks_exact(a.len().max(1))) {
                *o = dot_scalar(a, row);
            }
        }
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
        // SAFETY: this function's contract, which its caller keeps: the CPU has the features it
        // uses (an `IsaToken` proved them) and its pointers stay inside the slices checked before.
        unsafe {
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
    }

    /// Rows in groups of up to four, each with two accumulators (even and odd 16-value chunks).
    #[target_feature(enable = "avx512f,avx512bw")]
    pub unsafe fn dot_rows_avx512<T: FloatElement>(a: &[T], rows: &[T], out: &mut [f32]) {
        // SAFETY: this function's contract, which its caller keeps: the CPU has the features it
        // uses (an `IsaToken` proved them) and its pointers stay inside the slices checked before.
        unsafe {
            let n = a.len();
            let mut r = 0;
            while r + 4 <= out.len() {
                rows_avx512::<T, 4>(a, rows.as_ptr().add(r * n), &mut out[r..r + 4]);
                r += 4;
            }
            while r + 2 <= out.len() {
                rows_avx512::<T, 2>(a, rows.as_ptr().add(r * n), &mut out[r..r + 2]);
                r += 2;
            }
            if r < out.len() {
                rows_avx512::<T, 1>(a, rows.as_ptr().add(r * n), &mut out[r..r + 1]);
            }
        }
    }

    /// SAFETY (caller): `rows` points to `R` rows of `a.len()` values.
    #[target_feature(enable = "avx512f,avx512bw")]
    #[inline]
    unsafe fn rows_avx512<T: FloatElement, const R: usize>(
        a: &[T],
        rows: *const T,
        out: &mut [f32],
    ) {
        // SAFETY: this function's contract, which its caller keeps: the CPU has the features it
        // uses (an `IsaToken` proved them) and its pointers stay inside the slices checked before.
        unsafe {
            let n = a.len();
            let pa = a.as_ptr();
            let mut acc = [[_mm512_setzero_ps(); 2]; R];
            let mut i = 0;
            while i + 32 <= n {
                let (q0, q1) = (T::load16(pa.add(i)), T::load16(pa.add(i + 16)));
                for (r, acc_r) in acc.iter_mut().enumerate() {
                    let row = rows.add(r * n + i);
                    acc_r[0] = _mm512_fmadd_ps(q0, T::load16(row), acc_r[0]);
                    acc_r[1] = _mm512_fmadd_ps(q1, T::load16(row.add(16)), acc_r[1]);
                }
                i += 32;
            }
            while i < n {
                let mask: __mmask16 = ((1u32 << (n - i).min(16)) - 1) as __mmask16;
                let q = T::load16_masked(pa.add(i), mask);
                for (r, acc_r) in acc.iter_mut().enumerate() {
                    let row = T::load16_masked(rows.add(r * n + i), mask);
                    acc_r[0] = _mm512_fmadd_ps(q, row, acc_r[0]);
                }
                i += 16;
            }
            for (o, acc_r) in out.iter_mut().zip(acc) {
                *o = _mm512_reduce_add_ps(_mm512_add_ps(acc_r[0], acc_r[1]));
            }
        }
    }

    /// The AVX2 rows: groups of up to four, two 8-value accumulators each; the tail past a multiple of
    /// 8 in scalar.
    #[target_feature(enable = "avx2,fma,f16c")]
    pub unsafe fn dot_rows_avx2<T: FloatElement>(a: &[T], rows: &[T], out: &mut [f32]) {
        // SAFETY: this function's contract, which its caller keeps: the CPU has the features it
        // uses (an `IsaToken` proved them) and its pointers stay inside the slices checked before.
        unsafe {
            let n = a.len();
            let mut r = 0;
            while r + 4 <= out.len() {
                rows_avx2::<T, 4>(a, &rows[r * n..(r + 4) * n], &mut out[r..r + 4]);
                r += 4;
            }
            while r + 2 <= out.len() {
                rows_avx2::<T, 2>(a, &rows[r * n..(r + 2) * n], &mut out[r..r + 2]);
                r += 2;
            }
            if r < out.len() {
                rows_avx2::<T, 1>(a, &rows[r * n..(r + 1) * n], &mut out[r..r + 1]);
            }
        }
    }

    #[target_feature(enable = "avx2,fma,f16c")]
    #[inline]
    unsafe fn rows_avx2<T: FloatElement, const R: usize>(a: &[T], rows: &[T], out: &mut [f32]) {
        // SAFETY: this function's contract, which its caller keeps: the CPU has the features it
        // uses (an `IsaToken` proved them) and its pointers stay inside the slices checked before.
        unsafe {
            let n = a.len();
            let (pa, pr) = (a.as_ptr(), rows.as_ptr());
            let mut acc = [[_mm256_setzero_ps(); 2]; R];
            let mut i = 0;
            while i + 16 <= n {
                let (q0, q1) = (T::load8(pa.add(i)), T::load8(pa.add(i + 8)));
                for (r, acc_r) in acc.iter_mut().enumerate() {
                    let row = pr.add(r * n + i);
                    acc_r[0] = _mm256_fmadd_ps(q0, T::load8(row), acc_r[0]);
                    acc_r[1] = _mm256_fmadd_ps(q1, T::load8(row.add(8)), acc_r[1]);
                }
                i += 16;
            }
            while i + 8 <= n {
                let q = T::load8(pa.add(i));
                for (r, acc_r) in acc.iter_mut().enumerate() {
                    acc_r[0] = _mm256_fmadd_ps(q, T::load8(pr.add(r * n + i)), acc_r[0]);
                }
                i += 8;
            }
            let q = Quant::IDENTITY;
            for (r, (o, acc_r)) in out.iter_mut().zip(acc).enumerate() {
                let mut lanes = [0f32; 8];
                _mm256_storeu_ps(lanes.as_mut_ptr(), _mm256_add_ps(acc_r[0], acc_r[1]));
                let row = &rows[r * n..(r + 1) * n];
                let tail: f32 = (i..n).map(|k| a[k].decode(q) * row[k].decode(q)).sum();
                *o = lanes.iter().sum::<f32>() + tail;
            }
        }
    }

    #[target_feature(enable = "avx2,fma,f16c")]
    pub unsafe fn dot_avx2<T: FloatElement>(a: &[T], b: &[T]) -> f32 {
        // SAFETY: this function's contract, which its caller keeps: the CPU has the features it
        // uses (an `IsaToken` proved them) and its pointers stay inside the slices checked before.
        unsafe {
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
}

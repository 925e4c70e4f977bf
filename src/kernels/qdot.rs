//! Dot products of u8 feature vectors, exact in wrapping i32, so every ISA path gives the same value:
//! the int8 correlation lookup's inner loop and the int8 dot-product convolutions'.

use super::isa::{Isa, IsaToken};

/// `Σ (a[i] − za)·(b[i] − zb)` in wrapping i32 (exact whenever the result fits i32), any length.
pub fn dot_u8(isa: IsaToken, a: &[u8], za: i32, b: &[u8], zb: i32) -> i32 {
    assert_eq!(a.len(), b.len(), "dot of unequal lengths");
    let sums = match isa.isa() {
        Isa::Scalar => raw_sums_scalar(a, b),
        #[cfg(target_arch = "x86_64")]
        // SAFETY: an `IsaToken` is only made for a family the CPU has; lengths are equal.
        Isa::Avx2 => unsafe { x86::raw_sums_avx2(a, b) },
        #[cfg(target_arch = "x86_64")]
        // SAFETY: as above.
        Isa::Avx512 => unsafe { x86::raw_sums_avx512(a, b) },
        #[cfg(target_arch = "x86_64")]
        // SAFETY: as above.
        Isa::Vnni => unsafe { x86::raw_sums_vnni(a, b) },
        #[cfg(not(target_arch = "x86_64"))]
        _ => raw_sums_scalar(a, b),
    };
    // Σ(a−za)(b−zb) = Σab − zb·Σa − za·Σb + n·za·zb holds modulo 2^32, so wrapping sums are exact.
    let RawSums { ab, a: sa, b: sb } = sums;
    let n = a.len() as i32;
    ab.wrapping_sub(zb.wrapping_mul(sa))
        .wrapping_sub(za.wrapping_mul(sb))
        .wrapping_add(n.wrapping_mul(za).wrapping_mul(zb))
}

/// `out[r] = Σ rows[r·n + i]·q[i]` (`n = q.len()`, u8 × i8, no zero points) in wrapping i32 for the
/// `out.len()` rows stored one after the other: one query against consecutive feature vectors. The
/// caller shifts u8 query codes by −128 once (and corrects with the rows' sums), so that each row takes
/// one `vpdpbusd` per 64 bytes, its unsigned operand. Exact, so every ISA gives the same values.
pub fn dot_rows_u8_i8(isa: IsaToken, q: &[i8], rows: &[u8], out: &mut [i32]) {
    assert_eq!(
        rows.len(),
        q.len() * out.len(),
        "rows do not match the query"
    );
    match isa.isa() {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: an `IsaToken` is only made for a family the CPU has; lengths checked.
        Isa::Avx2 => unsafe { x86::dot_rows_avx2(q, rows, out) },
        #[cfg(target_arch = "x86_64")]
        // SAFETY: as above.
        Isa::Avx512 => unsafe { x86::dot_rows_avx512(q, rows, out) },
        #[cfg(target_arch = "x86_64")]
        // SAFETY: as above.
        Isa::Vnni => unsafe { x86::dot_rows_vnni(q, rows, out) },
        _ => {
            for (o, row) in out.iter_mut().zip(rows.chunks_exact(q.len().max(1))) {
                *o = dot_u8_i8_scalar(row, q);
            }
        }
    }
}

fn dot_u8_i8_scalar(row: &[u8], q: &[i8]) -> i32 {
    row.iter()
        .zip(q)
        .fold(0i32, |s, (&b, &a)| s.wrapping_add(b as i32 * a as i32))
}

/// `Σ a·b`, `Σ a`, `Σ b` in wrapping i32.
struct RawSums {
    ab: i32,
    a: i32,
    b: i32,
}

fn raw_sums_scalar(a: &[u8], b: &[u8]) -> RawSums {
    let mut s = RawSums { ab: 0, a: 0, b: 0 };
    for (&x, &y) in a.iter().zip(b) {
        s.ab = s.ab.wrapping_add(x as i32 * y as i32);
        s.a = s.a.wrapping_add(x as i32);
        s.b = s.b.wrapping_add(y as i32);
    }
    s
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use super::{dot_u8_i8_scalar, raw_sums_scalar, RawSums};
    use std::arch::x86_64::*;

    // ---- dot_rows_u8_i8 ----

    #[target_feature(enable = "avx512f,avx512bw")]
    pub unsafe fn dot_rows_avx512(q: &[i8], rows: &[u8], out: &mut [i32]) {
        // SAFETY: this function's contract, which its caller keeps: the CPU has the features it
        // uses (an `IsaToken` proved them) and its pointers stay inside the slices checked before.
        unsafe { dot_rows_512::<false>(q, rows, out) }
    }

    #[target_feature(enable = "avx512f,avx512bw,avx512vnni")]
    pub unsafe fn dot_rows_vnni(q: &[i8], rows: &[u8], out: &mut [i32]) {
        // SAFETY: this function's contract, which its caller keeps: the CPU has the features it
        // uses (an `IsaToken` proved them) and its pointers stay inside the slices checked before.
        unsafe { dot_rows_512::<true>(q, rows, out) }
    }

    /// Rows in groups of up to four sharing the query's loads. Inlined into the two entry points so
    /// the non-VNNI one is compiled without VNNI.
    #[inline(always)]
    unsafe fn dot_rows_512<const VNNI: bool>(q: &[i8], rows: &[u8], out: &mut [i32]) {
        // SAFETY: this function's contract, which its caller keeps: the CPU has the features it
        // uses (an `IsaToken` proved them) and its pointers stay inside the slices checked before.
        unsafe {
            let n = q.len();
            let mut r = 0;
            while r + 4 <= out.len() {
                rows_avx512::<4, VNNI>(q, rows.as_ptr().add(r * n), &mut out[r..r + 4]);
                r += 4;
            }
            while r + 2 <= out.len() {
                rows_avx512::<2, VNNI>(q, rows.as_ptr().add(r * n), &mut out[r..r + 2]);
                r += 2;
            }
            if r < out.len() {
                rows_avx512::<1, VNNI>(q, rows.as_ptr().add(r * n), &mut out[r..r + 1]);
            }
        }
    }

    /// SAFETY (caller): `rows` points to `R` rows of `q.len()` bytes; VNNI only where detected.
    #[inline(always)]
    unsafe fn rows_avx512<const R: usize, const VNNI: bool>(
        q: &[i8],
        rows: *const u8,
        out: &mut [i32],
    ) {
        // SAFETY: this function's contract, which its caller keeps: the CPU has the features it
        // uses (an `IsaToken` proved them) and its pointers stay inside the slices checked before.
        unsafe {
            let n = q.len();
            let low_bytes = _mm512_set1_epi16(0x00ff);
            let mut acc = [_mm512_setzero_si512(); R];
            for i in (0..n).step_by(64) {
                let mask = chunk_mask(n, i);
                let vq = _mm512_maskz_loadu_epi8(mask, q.as_ptr().add(i).cast());
                // The query's bytes sign-extended to 16 bits, even and odd ones.
                let q_even = _mm512_srai_epi16(_mm512_slli_epi16(vq, 8), 8);
                let q_odd = _mm512_srai_epi16(vq, 8);
                for (r, acc_r) in acc.iter_mut().enumerate() {
                    // Masked tail bytes are zero rows: they add nothing.
                    let vb = _mm512_maskz_loadu_epi8(mask, rows.add(r * n + i).cast());
                    if VNNI {
                        *acc_r = _mm512_dpbusd_epi32(*acc_r, vb, vq);
                    } else {
                        let even = _mm512_madd_epi16(_mm512_and_si512(vb, low_bytes), q_even);
                        let odd = _mm512_madd_epi16(_mm512_srli_epi16(vb, 8), q_odd);
                        *acc_r = _mm512_add_epi32(*acc_r, _mm512_add_epi32(even, odd));
                    }
                }
            }
            for (o, acc_r) in out.iter_mut().zip(acc) {
                *o = _mm512_reduce_add_epi32(acc_r);
            }
        }
    }

    /// The AVX2 rows, 32 bytes at a time, groups of up to four; the tail in scalar.
    #[target_feature(enable = "avx2,fma")]
    pub unsafe fn dot_rows_avx2(q: &[i8], rows: &[u8], out: &mut [i32]) {
        // SAFETY: this function's contract, which its caller keeps: the CPU has the features it
        // uses (an `IsaToken` proved them) and its pointers stay inside the slices checked before.
        unsafe {
            let n = q.len();
            let mut r = 0;
            while r + 4 <= out.len() {
                rows_avx2::<4>(q, &rows[r * n..(r + 4) * n], &mut out[r..r + 4]);
                r += 4;
            }
            while r + 2 <= out.len() {
                rows_avx2::<2>(q, &rows[r * n..(r + 2) * n], &mut out[r..r + 2]);
                r += 2;
            }
            if r < out.len() {
                rows_avx2::<1>(q, &rows[r * n..(r + 1) * n], &mut out[r..r + 1]);
            }
        }
    }

    #[target_feature(enable = "avx2,fma")]
    #[inline]
    unsafe fn rows_avx2<const R: usize>(q: &[i8], rows: &[u8], out: &mut [i32]) {
        // SAFETY: this function's contract, which its caller keeps: the CPU has the features it
        // uses (an `IsaToken` proved them) and its pointers stay inside the slices checked before.
        unsafe {
            let n = q.len();
            let full = n / 32 * 32;
            let low_bytes = _mm256_set1_epi16(0x00ff);
            let mut acc = [_mm256_setzero_si256(); R];
            for i in (0..full).step_by(32) {
                let vq = _mm256_loadu_si256(q.as_ptr().add(i).cast());
                let q_even = _mm256_srai_epi16(_mm256_slli_epi16(vq, 8), 8);
                let q_odd = _mm256_srai_epi16(vq, 8);
                for (r, acc_r) in acc.iter_mut().enumerate() {
                    let vb = _mm256_loadu_si256(rows.as_ptr().add(r * n + i).cast());
                    let even = _mm256_madd_epi16(_mm256_and_si256(vb, low_bytes), q_even);
                    let odd = _mm256_madd_epi16(_mm256_srli_epi16(vb, 8), q_odd);
                    *acc_r = _mm256_add_epi32(*acc_r, _mm256_add_epi32(even, odd));
                }
            }
            let mut sums = [0i32; 4];
            _mm_storeu_si128(sums.as_mut_ptr().cast(), horizontal_sums(acc));
            for (r, (o, sum)) in out.iter_mut().zip(sums).enumerate() {
                let tail = &rows[r * n + full..(r + 1) * n];
                *o = if tail.is_empty() {
                    sum
                } else {
                    sum.wrapping_add(dot_u8_i8_scalar(tail, &q[full..]))
                };
            }
        }
    }

    /// The lane sums of up to four vectors, in order, in one: three `vphaddd` and one add for a
    /// group, where a store and eight scalar adds per row cost as much as a quarter of its dot.
    #[target_feature(enable = "avx2")]
    #[inline]
    fn horizontal_sums<const R: usize>(acc: [__m256i; R]) -> __m128i {
        const { assert!(R <= 4) };
        let mut v = [_mm256_setzero_si256(); 4];
        v[..R].copy_from_slice(&acc);
        let low = _mm256_hadd_epi32(v[0], v[1]);
        let high = _mm256_hadd_epi32(v[2], v[3]);
        let quarters = _mm256_hadd_epi32(low, high);
        _mm_add_epi32(
            _mm256_castsi256_si128(quarters),
            _mm256_extracti128_si256::<1>(quarters),
        )
    }

    // ---- dot_u8 sums ----

    /// `Σ a·b` (u8 × u8 as even/odd 16-bit `vpmaddwd`, exact), `Σ a`, `Σ b` (`vpsadbw`), 32 bytes at a time.
    #[target_feature(enable = "avx2,fma")]
    pub unsafe fn raw_sums_avx2(a: &[u8], b: &[u8]) -> RawSums {
        // SAFETY: this function's contract, which its caller keeps: the CPU has the features it
        // uses (an `IsaToken` proved them) and its pointers stay inside the slices checked before.
        unsafe {
            let n = a.len() / 32 * 32;
            let low_bytes = _mm256_set1_epi16(0x00ff);
            let zero = _mm256_setzero_si256();
            let (mut ab, mut sa, mut sb) = (zero, zero, zero);
            for i in (0..n).step_by(32) {
                let va = _mm256_loadu_si256(a.as_ptr().add(i).cast());
                let vb = _mm256_loadu_si256(b.as_ptr().add(i).cast());
                let even = _mm256_madd_epi16(
                    _mm256_and_si256(va, low_bytes),
                    _mm256_and_si256(vb, low_bytes),
                );
                let odd = _mm256_madd_epi16(_mm256_srli_epi16(va, 8), _mm256_srli_epi16(vb, 8));
                ab = _mm256_add_epi32(ab, _mm256_add_epi32(even, odd));
                sa = _mm256_add_epi64(sa, _mm256_sad_epu8(va, zero));
                sb = _mm256_add_epi64(sb, _mm256_sad_epu8(vb, zero));
            }
            let (mut ab32, mut sa64, mut sb64) = ([0i32; 8], [0i64; 4], [0i64; 4]);
            _mm256_storeu_si256(ab32.as_mut_ptr().cast(), ab);
            _mm256_storeu_si256(sa64.as_mut_ptr().cast(), sa);
            _mm256_storeu_si256(sb64.as_mut_ptr().cast(), sb);
            let tail = raw_sums_scalar(&a[n..], &b[n..]);
            RawSums {
                ab: ab32.iter().fold(tail.ab, |s, &x| s.wrapping_add(x)),
                a: tail.a.wrapping_add(sa64.iter().sum::<i64>() as i32),
                b: tail.b.wrapping_add(sb64.iter().sum::<i64>() as i32),
            }
        }
    }

    /// Mask of the bytes of the 64-byte chunk at `i` that lie inside a length-`len` slice.
    fn chunk_mask(len: usize, i: usize) -> u64 {
        if len - i >= 64 {
            u64::MAX
        } else {
            (1u64 << (len - i)) - 1
        }
    }

    /// The AVX-512 sums, 64 bytes at a time; the masked tail loads zeros, which add nothing.
    #[target_feature(enable = "avx512f,avx512bw")]
    pub unsafe fn raw_sums_avx512(a: &[u8], b: &[u8]) -> RawSums {
        // SAFETY: this function's contract, which its caller keeps: the CPU has the features it
        // uses (an `IsaToken` proved them) and its pointers stay inside the slices checked before.
        unsafe {
            let low_bytes = _mm512_set1_epi16(0x00ff);
            let zero = _mm512_setzero_si512();
            let (mut ab, mut sa, mut sb) = (zero, zero, zero);
            for i in (0..a.len()).step_by(64) {
                let mask = chunk_mask(a.len(), i);
                let va = _mm512_maskz_loadu_epi8(mask, a.as_ptr().add(i).cast());
                let vb = _mm512_maskz_loadu_epi8(mask, b.as_ptr().add(i).cast());
                let even = _mm512_madd_epi16(
                    _mm512_and_si512(va, low_bytes),
                    _mm512_and_si512(vb, low_bytes),
                );
                let odd = _mm512_madd_epi16(_mm512_srli_epi16(va, 8), _mm512_srli_epi16(vb, 8));
                ab = _mm512_add_epi32(ab, _mm512_add_epi32(even, odd));
                sa = _mm512_add_epi64(sa, _mm512_sad_epu8(va, zero));
                sb = _mm512_add_epi64(sb, _mm512_sad_epu8(vb, zero));
            }
            RawSums {
                ab: _mm512_reduce_add_epi32(ab),
                a: _mm512_reduce_add_epi64(sa) as i32,
                b: _mm512_reduce_add_epi64(sb) as i32,
            }
        }
    }

    /// The VNNI sums: `vpdpbusd` wants a signed second operand, so `Σ a·b = Σ a·(b − 128) + 128·Σ a`.
    #[target_feature(enable = "avx512f,avx512bw,avx512vnni")]
    pub unsafe fn raw_sums_vnni(a: &[u8], b: &[u8]) -> RawSums {
        // SAFETY: this function's contract, which its caller keeps: the CPU has the features it
        // uses (an `IsaToken` proved them) and its pointers stay inside the slices checked before.
        unsafe {
            let zero = _mm512_setzero_si512();
            let flip = _mm512_set1_epi8(-128);
            let (mut ab, mut sa, mut sb) = (zero, zero, zero);
            for i in (0..a.len()).step_by(64) {
                let mask = chunk_mask(a.len(), i);
                let va = _mm512_maskz_loadu_epi8(mask, a.as_ptr().add(i).cast());
                let vb = _mm512_maskz_loadu_epi8(mask, b.as_ptr().add(i).cast());
                // Masked tail bytes are a = 0, so their (b − 128) = −128 adds nothing either.
                ab = _mm512_dpbusd_epi32(ab, va, _mm512_xor_si512(vb, flip));
                sa = _mm512_add_epi64(sa, _mm512_sad_epu8(va, zero));
                sb = _mm512_add_epi64(sb, _mm512_sad_epu8(vb, zero));
            }
            let sa = _mm512_reduce_add_epi64(sa) as i32;
            RawSums {
                ab: _mm512_reduce_add_epi32(ab).wrapping_add(sa.wrapping_mul(128)),
                a: sa,
                b: _mm512_reduce_add_epi64(sb) as i32,
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every ISA's row dots against the scalar loop: lengths with tails, extreme codes, row counts
    /// covering the groups of four, two and one.
    #[test]
    fn row_dots_match_the_scalar_loop_on_every_isa() {
        let mut s = 0x9e37_79b9_7f4a_7c15u64;
        let mut byte = || {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            (s >> 56) as u8
        };
        for (n, count) in [(256, 11), (100, 7), (33, 3), (5, 1)] {
            let mut q: Vec<i8> = (0..n).map(|_| byte() as i8).collect();
            let mut rows: Vec<u8> = (0..n * count).map(|_| byte()).collect();
            (q[0], rows[0], rows[n - 1]) = (-128, 255, 255);
            let expected: Vec<i32> = rows
                .chunks_exact(n)
                .map(|r| dot_u8_i8_scalar(r, &q))
                .collect();
            for isa in IsaToken::available() {
                let mut out = vec![0i32; count];
                dot_rows_u8_i8(isa, &q, &rows, &mut out);
                assert_eq!(out, expected, "{isa}, n = {n}");
            }
        }
    }
}

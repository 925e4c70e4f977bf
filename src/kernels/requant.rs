//! Fixed-point requantization, TFLite's scheme: an i32 accumulator times a real multiplier held as
//! `multiplier · 2^-shift`, rounded once, plus the output zero point, clamped to u8.

use super::isa::{Isa, IsaToken};
use super::shape::NR;

/// Output stage of one NR-channel panel: `value_j = zero[j] + round(acc_j · multiplier[j] / 2^shift[j])`
/// (round half up, see `requantize`), clamped to `[if relu { zero[j] } else { 0 }, 255]`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Requant {
    pub multiplier: [i32; NR],
    /// 1..=62.
    pub shift: [i32; NR],
    /// The output zero point, 0..=255.
    pub zero: [i32; NR],
    pub relu: bool,
}

/// `real ≈ multiplier · 2^-shift` with `multiplier` in `[2^30, 2^31)` and `shift` in `1..=62` (relative
/// error ≤ 2^-31); `real == 0` gives `(0, 31)`. Panics when `real` is negative, not finite, or outside
/// the representable range `[2^-32, 2^30)` (see `checked_multiplier`).
pub fn quantize_multiplier(real: f64) -> (i32, i32) {
    checked_multiplier(real).unwrap_or_else(|e| panic!("{e}"))
}

/// `quantize_multiplier`, or why `real` has no representation.
pub fn checked_multiplier(real: f64) -> Result<(i32, i32), String> {
    if !(real.is_finite() && real >= 0.0) {
        return Err(format!(
            "requantization multiplier {real} is not a finite non-negative number"
        ));
    }
    if real == 0.0 {
        return Ok((0, 31));
    }
    let out_of_range = || format!("requantization multiplier {real} outside [2^-32, 2^30)");
    // real = 1.f · 2^e; subnormals (exponent field 0) land far outside the range and fail below.
    let e = ((real.to_bits() >> 52) & 0x7ff) as i32 - 1023;
    let mut shift = 30 - e;
    let in_range = |shift: i32| (1..=62).contains(&shift);
    if !in_range(shift) {
        return Err(out_of_range());
    }
    // Scaling by a power of two is exact, so this is the only rounding.
    let mut multiplier = (real * 2f64.powi(shift)).round() as i64;
    if multiplier == 1 << 31 {
        multiplier >>= 1;
        shift -= 1;
        if !in_range(shift) {
            return Err(out_of_range());
        }
    }
    Ok((multiplier as i32, shift))
}

/// The scalar specification of one output before zero point and clamp:
/// `(acc · multiplier + 2^(shift−1)) >> shift` in i64 (arithmetic shift: round half up), saturated to i32.
pub fn requantize(acc: i32, multiplier: i32, shift: i32) -> i32 {
    assert!((1..=62).contains(&shift), "shift {shift} outside 1..=62");
    // |acc · multiplier| ≤ 2^62, so adding the rounding term (≤ 2^61) cannot overflow.
    let v = (acc as i64 * multiplier as i64 + (1i64 << (shift - 1))) >> shift;
    v.clamp(i32::MIN as i64, i32::MAX as i64) as i32
}

/// One output code: zero point added and clamped as `Requant` says.
pub fn output(acc: i32, rq: &Requant, j: usize) -> u8 {
    output_clamped(acc, rq, j, rq.relu)
}

/// `output` with `relu` in place of the stage's own.
pub fn output_clamped(acc: i32, rq: &Requant, j: usize, relu: bool) -> u8 {
    let lo = if relu { rq.zero[j] } else { 0 };
    rq.zero[j]
        .saturating_add(requantize(acc, rq.multiplier[j], rq.shift[j]))
        .clamp(lo, 255) as u8
}

/// `output_clamped` of the 16 accumulators of channels `lane..lane + 16` of `rq`, the first
/// `dst.len()` of them stored to `dst`.
pub fn store_codes(
    isa: IsaToken,
    acc: &[i32; 16],
    rq: &Requant,
    lane: usize,
    relu: bool,
    dst: &mut [u8],
) {
    assert!(lane + 16 <= NR && dst.len() <= 16, "16 lanes of one panel");
    match isa.isa() {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: an `IsaToken` is only made for a family the CPU has (each of them has AVX2 and
        // FMA); the lanes read and the bytes written were checked above.
        Isa::Avx2 | Isa::Avx512 | Isa::Vnni => unsafe {
            let acc = std::array::from_fn(|v| {
                std::arch::x86_64::_mm256_loadu_si256(acc.as_ptr().add(8 * v).cast())
            });
            x86::store_codes_256(acc, rq, lane, relu, dst.as_mut_ptr(), dst.len())
        },
        _ => {
            for (j, o) in dst.iter_mut().enumerate() {
                *o = output_clamped(acc[j], rq, lane + j, relu);
            }
        }
    }
}

#[cfg(target_arch = "x86_64")]
pub(super) mod x86 {
    use super::Requant;
    use std::arch::x86_64::*;

    /// `qtile`'s `scale_even_512` on 4 lanes. AVX2 has no 64-bit arithmetic shift: `x + 2^62` is
    /// non-negative (|x · m| < 2^62) and below 2^64, so its logical shift is
    /// `floor(x / 2^s) + 2^(62−s)` exactly.
    #[target_feature(enable = "avx2,fma")]
    #[inline]
    fn requant_even_256(x: __m256i, m: __m256i, s: __m256i) -> __m256i {
        let one = _mm256_set1_epi64x(1);
        let bias = _mm256_set1_epi64x(1 << 62);
        let round = _mm256_sllv_epi64(one, _mm256_sub_epi64(s, one));
        let sum = _mm256_add_epi64(_mm256_mul_epi32(x, m), round);
        let y = _mm256_sub_epi64(
            _mm256_srlv_epi64(_mm256_add_epi64(sum, bias), s),
            _mm256_srlv_epi64(bias, s),
        );
        let (hi, lo) = (_mm256_set1_epi64x(256), _mm256_set1_epi64x(-256));
        let y = _mm256_blendv_epi8(y, hi, _mm256_cmpgt_epi64(y, hi));
        _mm256_blendv_epi8(y, lo, _mm256_cmpgt_epi64(lo, y))
    }

    /// `f` of the even i32 lanes and of the odd ones (moved to the even positions), each with its
    /// multiplier and shift: the 64-bit products of `_mm256_mul_epi32` take the even lanes.
    #[target_feature(enable = "avx2,fma")]
    #[inline]
    fn in_halves(
        acc: __m256i,
        m: __m256i,
        s: __m256i,
        f: impl Fn(__m256i, __m256i, __m256i) -> __m256i,
    ) -> [__m256i; 2] {
        let s_even = _mm256_and_si256(s, _mm256_set1_epi64x(0xffff_ffff));
        let odd = |x| _mm256_srli_epi64(x, 32);
        [f(acc, m, s_even), f(odd(acc), odd(m), odd(s))]
    }

    /// `requant_even_256` of all 8 lanes when every shift is at least 32, as real multipliers below
    /// ½ (all of the network's) have: the rounded i64 sum's high half is its floor over 2³², and
    /// the rest of the shift an i32 arithmetic shift (floors of power-of-two quotients compose),
    /// with no clamp needed, as |acc · m| < 2⁶² makes |result| < 2³⁰.
    #[target_feature(enable = "avx2,fma")]
    #[inline]
    fn requant_wide_256(acc: __m256i, m: __m256i, s: __m256i) -> __m256i {
        let one = _mm256_set1_epi64x(1);
        let high = |x: __m256i, m: __m256i, s: __m256i| {
            let round = _mm256_sllv_epi64(one, _mm256_sub_epi64(s, one));
            _mm256_add_epi64(_mm256_mul_epi32(x, m), round)
        };
        let [even, odd] = in_halves(acc, m, s, high);
        let floors = _mm256_blend_epi32(_mm256_srli_epi64(even, 32), odd, 0b1010_1010);
        _mm256_srav_epi32(floors, _mm256_sub_epi32(s, _mm256_set1_epi32(32)))
    }

    /// Requantized codes (as i32 lanes) of the 8 accumulators of channels `c..c + 8`.
    ///
    /// SAFETY (caller): the CPU has AVX2 and FMA, and `c + 8 ≤ NR`.
    #[target_feature(enable = "avx2,fma")]
    #[inline]
    unsafe fn requant_256(acc: __m256i, rq: &Requant, c: usize, relu: bool) -> __m256i {
        // SAFETY: this function's contract: `c + 8 ≤ NR` lanes of each array.
        unsafe {
            let m = _mm256_loadu_si256(rq.multiplier.as_ptr().add(c).cast());
            let s = _mm256_loadu_si256(rq.shift.as_ptr().add(c).cast());
            let zero = _mm256_loadu_si256(rq.zero.as_ptr().add(c).cast());
            let lo = if relu { zero } else { _mm256_setzero_si256() };
            let narrow = _mm256_cmpgt_epi32(_mm256_set1_epi32(32), s);
            let y = if _mm256_testz_si256(narrow, narrow) == 1 {
                requant_wide_256(acc, m, s)
            } else {
                let [even, odd] = in_halves(acc, m, s, |x, m, s| requant_even_256(x, m, s));
                _mm256_blend_epi32(even, _mm256_slli_epi64(odd, 32), 0b1010_1010)
            };
            _mm256_min_epi32(
                _mm256_max_epi32(_mm256_add_epi32(y, zero), lo),
                _mm256_set1_epi32(255),
            )
        }
    }

    /// The codes of the 16 accumulators `acc` of channels `c..c + 16`, the first `n ≤ 16` stored
    /// from `dst` on.
    ///
    /// SAFETY (caller): the CPU has AVX2 and FMA, `c + 16 ≤ NR`, and `dst` is valid for `n` bytes.
    #[target_feature(enable = "avx2,fma")]
    #[inline]
    pub unsafe fn store_codes_256(
        acc: [__m256i; 2],
        rq: &Requant,
        c: usize,
        relu: bool,
        dst: *mut u8,
        n: usize,
    ) {
        // SAFETY: this function's contract.
        unsafe {
            let lo8 = requant_256(acc[0], rq, c, relu);
            let hi8 = requant_256(acc[1], rq, c + 8, relu);
            // packs interleaves 128-bit lanes; the permute restores channel order before the byte pack.
            let words = _mm256_permute4x64_epi64(_mm256_packs_epi32(lo8, hi8), 0b11_01_10_00);
            let bytes = _mm_packus_epi16(
                _mm256_castsi256_si128(words),
                _mm256_extracti128_si256(words, 1),
            );
            if n == 16 {
                _mm_storeu_si128(dst.cast(), bytes);
            } else {
                let mut tmp = [0u8; 16];
                _mm_storeu_si128(tmp.as_mut_ptr().cast(), bytes);
                core::ptr::copy_nonoverlapping(tmp.as_ptr(), dst, n);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kernels::noise;

    /// Every ISA's output stage is the scalar one, for shifts on both sides of 32 within and across
    /// 8-lane groups, extreme accumulators and multipliers, with and without ReLU.
    #[test]
    fn store_codes_matches_the_scalar_output_stage() {
        let shifts = [1, 2, 17, 31, 32, 33, 40, 61, 62];
        for case in 0..400u64 {
            let v = noise(case, 3 * NR + 16);
            let pick = |x: f32, n: usize| ((x + 1.0) * 0.5 * n as f32) as usize % n;
            let mut rq = Requant {
                multiplier: [0; NR],
                shift: [0; NR],
                zero: [0; NR],
                relu: case % 2 == 0,
            };
            for j in 0..NR {
                rq.multiplier[j] = match case % 3 {
                    0 => (v[j] * i32::MAX as f32) as i32,
                    1 => quantize_multiplier(2f64.powf(-12.0 * f64::from(v[j] + 1.0))).0,
                    _ => [i32::MIN, i32::MAX, 1 << 30][j % 3],
                };
                // Half the cases keep every shift of a group at 32 or more, the others mix them.
                let wide = &shifts[4..];
                rq.shift[j] = if case % 4 < 2 {
                    wide[pick(v[NR + j], wide.len())]
                } else {
                    shifts[pick(v[NR + j], shifts.len())]
                };
                rq.zero[j] = pick(v[2 * NR + j], 256) as i32;
            }
            let acc: [i32; 16] = std::array::from_fn(|l| match (case + l as u64) % 5 {
                0 => i32::MIN,
                1 => i32::MAX,
                _ => (v[3 * NR + l] * 2f32.powi((case % 31) as i32)) as i32,
            });
            let lane = 16 * (case as usize % 2);
            let expected: Vec<u8> = (0..16)
                .map(|j| output_clamped(acc[j], &rq, lane + j, rq.relu))
                .collect();
            for isa in IsaToken::available() {
                let n = 16 - case as usize % 3;
                let mut got = vec![0u8; n];
                store_codes(isa, &acc, &rq, lane, rq.relu, &mut got);
                assert_eq!(got, expected[..n], "{isa:?} case {case}");
            }
        }
    }
}

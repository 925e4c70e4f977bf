//! Fixed-point requantization, TFLite's scheme: an i32 accumulator times a real multiplier held as
//! `multiplier · 2^-shift`, rounded once, plus the output zero point, clamped to u8.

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
    let lo = if rq.relu { rq.zero[j] } else { 0 };
    rq.zero[j]
        .saturating_add(requantize(acc, rq.multiplier[j], rq.shift[j]))
        .clamp(lo, 255) as u8
}

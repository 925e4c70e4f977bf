//! `exp`, `sigmoid` and `tanh` as straight-line f32 arithmetic, so that the element-wise loops that
//! call them inline and vectorise (libm's are opaque calls, about 5% of an f32 frame). Only IEEE
//! additions, multiplications and divisions, no fused operations, so every ISA path and every vector
//! width computes the same bits. Errors against libm: `exp` within 2 ulp, `sigmoid` and `tanh` within
//! 2.4e-7 absolute (tested below).

/// Round-to-nearest-even by adding and subtracting 1.5·2^23 (exact for |x| < 2^22).
const ROUNDER: f32 = 12_582_912.0;
const LOG2_E: f32 = std::f32::consts::LOG2_E;
/// ln 2 split in a part with few mantissa bits (so that `n · LN2_HI` is exact) and the rest.
const LN2_HI: f32 = 0.693_145_75;
const LN2_LO: f32 = 1.428_606_8e-6;

/// e^x for x in [-87, 88] (clamped outside it, where the result is within a rounding of the
/// subnormal/overflow limits the network never reaches); NaN stays NaN.
#[inline(always)]
pub fn exp(x: f32) -> f32 {
    let x = x.clamp(-87.0, 88.0);
    let shifted = x * LOG2_E + ROUNDER;
    let n = shifted - ROUNDER;
    // n as an integer, read from the mantissa (exact, as above): a saturating `n as i32` would
    // compile to a scalar conversion per lane and keep the loops calling this from vectorising.
    let k = shifted.to_bits() as i32 - ROUNDER.to_bits() as i32;
    let r = (x - n * LN2_HI) - n * LN2_LO;
    // Taylor series of e^r to degree 7 on |r| <= ln2/2: truncation below 3e-9 relative.
    let p = 1.0 / 5040.0;
    let p = p * r + 1.0 / 720.0;
    let p = p * r + 1.0 / 120.0;
    let p = p * r + 1.0 / 24.0;
    let p = p * r + 1.0 / 6.0;
    let p = p * r + 0.5;
    let p = p * r + 1.0;
    let p = p * r + 1.0;
    p * f32::from_bits(((k + 127) as u32) << 23)
}

#[inline(always)]
pub fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + exp(-x))
}

/// tanh from e^(-2|x|) (never overflows), with the sign restored.
#[inline(always)]
pub fn tanh(x: f32) -> f32 {
    let e = exp(-2.0 * x.abs());
    ((1.0 - e) / (1.0 + e)).copysign(x)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn samples() -> impl Iterator<Item = f32> {
        (-200_000..=200_000)
            .map(|i| i as f32 * 1e-4)
            .chain([0.0, -0.0, 1e-30, -1e-30])
    }

    #[test]
    fn exp_is_within_two_ulp_of_libm() {
        for x in samples().filter(|x| (-87.0..=88.0).contains(x)) {
            let (fast, exact) = (exp(x), f64::from(x).exp());
            let ulp = f64::from(f32::EPSILON) * exact;
            assert!(
                (f64::from(fast) - exact).abs() <= 2.0 * ulp,
                "exp({x}) = {fast}, libm {exact}"
            );
        }
    }

    #[test]
    fn sigmoid_and_tanh_are_within_tolerance_of_libm() {
        for x in samples() {
            let s = 1.0 / (1.0 + (-f64::from(x)).exp());
            assert!((f64::from(sigmoid(x)) - s).abs() <= 2.4e-7, "sigmoid({x})");
            let t = f64::from(x).tanh();
            assert!((f64::from(tanh(x)) - t).abs() <= 2.4e-7, "tanh({x})");
        }
        assert_eq!(sigmoid(-1000.0), 1.0 / (1.0 + exp(1000.0)));
        assert_eq!((tanh(50.0), tanh(-50.0)), (1.0, -1.0));
    }

    #[test]
    fn nan_stays_nan() {
        assert!(exp(f32::NAN).is_nan() && sigmoid(f32::NAN).is_nan() && tanh(f32::NAN).is_nan());
    }
}

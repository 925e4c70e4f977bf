//! The element types of the three precisions and how a stored value maps to a real number.
//!
//! f32 and f16 store reals directly. int8 tensors store `u8` codes with a per-tensor scale and zero
//! point (TFLite's asymmetric uint8): `real = (code − zero) · scale`. A view's `Quant` travels with its
//! `Layout`; for the float types it is `Quant::IDENTITY` and ignored.

use super::isa::Halves;
#[cfg(target_arch = "x86_64")]
use super::simd::Simd;
use half::f16;

#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Quant {
    pub scale: f32,
    pub zero: i32,
}

impl Quant {
    pub const IDENTITY: Quant = Quant {
        scale: 1.0,
        zero: 0,
    };

    /// The u8 quantization whose 256 codes cover `[lo, hi]`, widened to contain 0 so that zero (the
    /// convolutions' padding, ReLU's floor) is exact.
    pub fn covering(lo: f32, hi: f32) -> Quant {
        let (lo, hi) = (lo.min(0.0) as f64, hi.max(0.0) as f64);
        if hi - lo < 1e-12 {
            return Quant {
                scale: 1.0,
                zero: 0,
            };
        }
        let scale = (hi - lo) / 255.0;
        let zero = (-lo / scale).round().clamp(0.0, 255.0) as i32;
        Quant {
            scale: scale as f32,
            zero,
        }
    }
}

/// Types a tensor buffer may hold (the arena carves them out of one block of words): plain data,
/// valid for any bit pattern, alignment at most 4.
pub trait Pod: Copy + 'static {}
impl Pod for f32 {}
impl Pod for f16 {}
impl Pod for u8 {}
impl Pod for i8 {}
impl Pod for i32 {}
impl Pod for Quant {}

/// A stored tensor element.
pub trait Element: Copy + Default + Send + Sync + PartialEq + std::fmt::Debug + 'static {
    const NAME: &'static str;
    /// Every value of the type, where there are few enough to tabulate a function of them (int8).
    const CODES: Option<[Self; 256]> = None;
    fn decode(self, q: Quant) -> f32;
    fn encode(v: f32, q: Quant) -> Self;
    /// `dst[i] = src[i].decode(q)` over the shorter of the two, converting as `halves` says.
    #[inline(always)]
    fn decode_slice(src: &[Self], q: Quant, dst: &mut [f32], _halves: Halves) {
        for (d, s) in dst.iter_mut().zip(src) {
            *d = s.decode(q);
        }
    }
    /// `dst[i] = encode(src[i], q)` over the shorter of the two, converting as `halves` says.
    #[inline(always)]
    fn encode_slice(src: &[f32], q: Quant, dst: &mut [Self], _halves: Halves) {
        for (d, &s) in dst.iter_mut().zip(src) {
            *d = Self::encode(s, q);
        }
    }
    /// Position in `CODES` (only called for types that have them).
    fn code(self) -> usize {
        unreachable!("{} has no code table", Self::NAME)
    }
}

impl Element for f32 {
    const NAME: &'static str = "f32";
    #[inline(always)]
    fn decode(self, _: Quant) -> f32 {
        self
    }
    #[inline(always)]
    fn encode(v: f32, _: Quant) -> f32 {
        v
    }
}

/// IEEE half conversions as plain integer arithmetic: `half`'s own check for F16C at every call costs
/// more than the conversion in element-wise loops, and these inline and vectorise. Both are exact (round
/// to nearest even), so they agree with F16C, which the kernels use.
impl Element for f16 {
    const NAME: &'static str = "f16";
    #[inline(always)]
    fn decode(self, _: Quant) -> f32 {
        let h = self.to_bits() as u32;
        let magnitude = (h & 0x7fff) << 13;
        let exponent = magnitude & 0x0f80_0000;
        let bits = if exponent == 0x0f80_0000 {
            magnitude + 0x7000_0000 // infinity or NaN
        } else if exponent == 0 {
            // Subnormal (or zero): let the float unit normalise it.
            (f32::from_bits(magnitude + 0x3880_0000) - f32::from_bits(0x3880_0000)).to_bits()
        } else {
            magnitude + 0x3800_0000
        };
        f32::from_bits(bits | (h & 0x8000) << 16)
    }
    #[inline(always)]
    fn encode(v: f32, _: Quant) -> f16 {
        let b = v.to_bits();
        let sign = (b >> 16) & 0x8000;
        let a = b & 0x7fff_ffff;
        let h = if a >= 0x4780_0000 {
            if a > 0x7f80_0000 {
                0x7e00 // NaN
            } else {
                0x7c00 // overflow to infinity
            }
        } else if a < 0x3880_0000 {
            // Subnormal result: adding 0.5 aligns the f16 unit with the float's last bit.
            (f32::from_bits(a) + 0.5).to_bits() - 0x3f00_0000
        } else {
            let odd = (a >> 13) & 1;
            (a.wrapping_add(0xc800_0fff) + odd) >> 13
        };
        f16::from_bits((sign | h) as u16)
    }
    #[inline(always)]
    fn decode_slice(src: &[f16], q: Quant, dst: &mut [f32], halves: Halves) {
        let n = src.len().min(dst.len());
        let vectors = if halves.f16c() { n / 8 * 8 } else { 0 };
        #[cfg(target_arch = "x86_64")]
        for j in (0..vectors).step_by(8) {
            // SAFETY: `halves` allows F16C only on a CPU that has it, in code compiled with it and
            // AVX; `j + 8 ≤ n` values lie in both slices.
            unsafe { f32::store8(dst.as_mut_ptr().add(j), f16::load8(src.as_ptr().add(j))) }
        }
        for (d, s) in dst[vectors..n].iter_mut().zip(&src[vectors..n]) {
            *d = s.decode(q);
        }
    }
    #[inline(always)]
    fn encode_slice(src: &[f32], q: Quant, dst: &mut [f16], halves: Halves) {
        let n = src.len().min(dst.len());
        let vectors = if halves.f16c() { n / 8 * 8 } else { 0 };
        #[cfg(target_arch = "x86_64")]
        for j in (0..vectors).step_by(8) {
            // SAFETY: as in `decode_slice`.
            unsafe { f16::store8(dst.as_mut_ptr().add(j), f32::load8(src.as_ptr().add(j))) }
        }
        for (d, &s) in dst[vectors..n].iter_mut().zip(&src[vectors..n]) {
            *d = f16::encode(s, q);
        }
    }
}

const fn all_codes() -> [u8; 256] {
    let mut codes = [0u8; 256];
    let mut i = 0;
    while i < 256 {
        codes[i] = i as u8;
        i += 1;
    }
    codes
}

impl Element for u8 {
    const NAME: &'static str = "int8";
    const CODES: Option<[u8; 256]> = Some(all_codes());
    #[inline(always)]
    fn code(self) -> usize {
        self as usize
    }
    #[inline(always)]
    fn decode(self, q: Quant) -> f32 {
        (self as i32 - q.zero) as f32 * q.scale
    }
    /// Round half to even, saturate to 0..=255 (NaN encodes as the zero point). Adding 1.5·2^23 rounds
    /// the clamped value to an integer held in the low mantissa bits, read back as an integer
    /// difference: `round` is a library call on baseline x86-64, and the saturating `f32 as i32`
    /// compiles to a scalar NaN check per lane even inside vector loops.
    #[inline(always)]
    fn encode(v: f32, q: Quant) -> u8 {
        const MAGIC: f32 = 12_582_912.0;
        let x = v / q.scale;
        let x = if x.is_nan() {
            0.0
        } else {
            x.clamp(-256.0, 256.0)
        };
        let rounded = (x + MAGIC).to_bits() as i32 - MAGIC.to_bits() as i32;
        (rounded + q.zero).clamp(0, 255) as u8
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kernels::isa::IsaToken;

    /// Every copy's slice conversions of f16 (F16C in the vector copies) against the element-wise
    /// integer ones: all 65 536 halves decoded, and f32 values around every half's range (ties,
    /// subnormals, overflow, odd lengths for the tails) encoded; NaN only has to stay NaN.
    #[test]
    fn f16_slice_conversions_agree_with_the_integer_ones_on_every_isa() {
        let same = |a: f32, b: f32| a.to_bits() == b.to_bits() || (a.is_nan() && b.is_nan());
        let halves: Vec<f16> = (0..=u16::MAX).map(f16::from_bits).collect();
        let mut reals: Vec<f32> = (0..=u16::MAX)
            .flat_map(|h| {
                let v = f16::from_bits(h).decode(Quant::IDENTITY).to_bits();
                // The value, the ties and neighbours around it in f32.
                [
                    v,
                    v + 1,
                    v.wrapping_sub(1),
                    v + 0x1000,
                    v + 0xfff,
                    v + 0x1001,
                ]
            })
            .map(f32::from_bits)
            .collect();
        reals.extend([f32::MAX, f32::MIN, 65520.0, -65520.0, 65519.99, 1e-10, -0.0]);
        for isa in IsaToken::available() {
            for len in [halves.len(), 13] {
                let mut decoded = vec![0f32; len];
                isa.vectorised(|h| {
                    f16::decode_slice(&halves[..len], Quant::IDENTITY, &mut decoded, h)
                });
                for (v, d) in halves.iter().zip(&decoded) {
                    assert!(
                        same(v.decode(Quant::IDENTITY), *d),
                        "{isa}: {v:?} decoded as {d}"
                    );
                }
            }
            for len in [reals.len(), 13] {
                let mut encoded = vec![f16::ZERO; len];
                isa.vectorised(|h| {
                    f16::encode_slice(&reals[..len], Quant::IDENTITY, &mut encoded, h)
                });
                for (&v, e) in reals.iter().zip(&encoded) {
                    let want = f16::encode(v, Quant::IDENTITY);
                    let ok = want.to_bits() == e.to_bits() || (want.is_nan() && e.is_nan());
                    assert!(
                        ok,
                        "{isa}: {v} ({:#x}) encoded as {e:?}, not {want:?}",
                        v.to_bits()
                    );
                }
            }
        }
    }

    /// The u8 encoding against its definition: ties to even, saturation, NaN to the zero point.
    #[test]
    fn u8_encoding_rounds_half_to_even_and_saturates() {
        let definition = |v: f32, q: Quant| {
            let x = v / q.scale;
            let code = if x.is_nan() {
                0
            } else {
                x.round_ties_even().clamp(-256.0, 256.0) as i32
            };
            (code + q.zero).clamp(0, 255) as u8
        };
        let special = [
            f32::NAN,
            f32::INFINITY,
            f32::NEG_INFINITY,
            f32::MAX,
            f32::MIN,
            0.0,
            -0.0,
        ];
        for q in [
            Quant::covering(-1.0, 1.0),
            Quant::covering(0.0, 1.0),
            Quant::covering(-3.7, 0.2),
        ] {
            let steps = (-1200..=1200).map(|k| k as f32 * 0.25 * q.scale);
            let offsets = (-400..=400).map(|k| k as f32 * 0.37);
            for v in steps.chain(offsets).chain(special) {
                assert_eq!(u8::encode(v, q), definition(v, q), "{v} with {q:?}");
            }
        }
    }
}

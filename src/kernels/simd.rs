//! Vector loads and stores of the stored types, as f32 lanes. They are `inline(always)` without target
//! features of their own so that they inline into the `target_feature` kernels calling them, which
//! enable what the intrinsics need: AVX-512 F + BW for the 16-lane helpers, AVX2 + F16C for the 8-lane ones.

use super::element::Element;
use half::f16;
#[cfg(target_arch = "x86_64")]
use std::arch::x86_64::*;

/// f32 values a tile's row buffer holds (per row): f16 input rows are widened this many at a time.
pub const BUF: usize = 128;

pub trait Simd: Copy + Default {
    /// How many reduction values of an input row are widened at once into a tile's f32 row buffer
    /// (at most `BUF`, a multiple of 16); `usize::MAX` for f32, whose rows are read in place.
    const CHUNK: usize;
    /// Whether this type's AVX-512 tile of more than a register tile of pixels widens each weight
    /// block to f32 once for the run (`x86::wide_avx512`) instead of reading the weights in place.
    const WIDE: bool;
    #[cfg(target_arch = "x86_64")]
    unsafe fn load16(p: *const Self) -> __m512;
    #[cfg(target_arch = "x86_64")]
    unsafe fn load16_masked(p: *const Self, mask: __mmask16) -> __m512;
    #[cfg(target_arch = "x86_64")]
    unsafe fn store16_masked(p: *mut Self, mask: __mmask16, v: __m512);
    #[cfg(target_arch = "x86_64")]
    unsafe fn load8(p: *const Self) -> __m256;
    #[cfg(target_arch = "x86_64")]
    unsafe fn store8(p: *mut Self, v: __m256);
    /// Writes the `len ≤ CHUNK` values at `src` to `dst` as f32, f16 with 8-lane F16C conversions
    /// (AVX-512 widens in `x86::rows16`; f32 tiles read their rows in place and never call this).
    /// `dst` has room for `len` rounded up to a multiple of 8; a last vector reaching past `len` reads
    /// the values after it where they lie before `end` (the end of the slice `src` is in), else a copy
    /// of the tail.
    #[cfg(target_arch = "x86_64")]
    unsafe fn widen8(src: *const Self, len: usize, dst: *mut f32, end: *const Self);
}

impl Simd for f32 {
    const CHUNK: usize = usize::MAX;
    const WIDE: bool = false;
    #[cfg(target_arch = "x86_64")]
    #[inline(always)]
    unsafe fn load16(p: *const f32) -> __m512 {
        // SAFETY: this function's contract, which its caller keeps: the CPU has the features it
        // uses (an `IsaToken` proved them) and its pointers stay inside the slices checked before.
        unsafe { _mm512_loadu_ps(p) }
    }
    #[cfg(target_arch = "x86_64")]
    #[inline(always)]
    unsafe fn load16_masked(p: *const f32, mask: __mmask16) -> __m512 {
        // SAFETY: this function's contract, which its caller keeps: the CPU has the features it
        // uses (an `IsaToken` proved them) and its pointers stay inside the slices checked before.
        unsafe { _mm512_maskz_loadu_ps(mask, p) }
    }
    #[cfg(target_arch = "x86_64")]
    #[inline(always)]
    unsafe fn store16_masked(p: *mut f32, mask: __mmask16, v: __m512) {
        // SAFETY: this function's contract, which its caller keeps: the CPU has the features it
        // uses (an `IsaToken` proved them) and its pointers stay inside the slices checked before.
        unsafe { _mm512_mask_storeu_ps(p, mask, v) }
    }
    #[cfg(target_arch = "x86_64")]
    #[inline(always)]
    unsafe fn load8(p: *const f32) -> __m256 {
        // SAFETY: this function's contract, which its caller keeps: the CPU has the features it
        // uses (an `IsaToken` proved them) and its pointers stay inside the slices checked before.
        unsafe { _mm256_loadu_ps(p) }
    }
    #[cfg(target_arch = "x86_64")]
    #[inline(always)]
    unsafe fn store8(p: *mut f32, v: __m256) {
        // SAFETY: this function's contract, which its caller keeps: the CPU has the features it
        // uses (an `IsaToken` proved them) and its pointers stay inside the slices checked before.
        unsafe { _mm256_storeu_ps(p, v) }
    }
    #[cfg(target_arch = "x86_64")]
    #[inline(always)]
    unsafe fn widen8(src: *const f32, len: usize, dst: *mut f32, _: *const f32) {
        // SAFETY: this function's contract, which its caller keeps: `len` values at `src`, room at `dst`.
        unsafe { core::ptr::copy_nonoverlapping(src, dst, len) }
    }
}

/// Round to nearest even (as `f16::from_f32`), whatever MXCSR says.
#[cfg(target_arch = "x86_64")]
const ROUND: i32 = _MM_FROUND_TO_NEAREST_INT;

impl Simd for f16 {
    const CHUNK: usize = BUF;
    const WIDE: bool = true;
    #[cfg(target_arch = "x86_64")]
    #[inline(always)]
    unsafe fn load16(p: *const f16) -> __m512 {
        // SAFETY: this function's contract, which its caller keeps: the CPU has the features it
        // uses (an `IsaToken` proved them) and its pointers stay inside the slices checked before.
        unsafe { _mm512_cvtph_ps(_mm256_loadu_si256(p.cast())) }
    }
    #[cfg(target_arch = "x86_64")]
    #[inline(always)]
    unsafe fn load16_masked(p: *const f16, mask: __mmask16) -> __m512 {
        // SAFETY: this function's contract, which its caller keeps: the CPU has the features it
        // uses (an `IsaToken` proved them) and its pointers stay inside the slices checked before.
        unsafe {
            // A 32-lane masked load (AVX-512 BW; the 16-lane form would need VL) of which 16 are used.
            let h = _mm512_maskz_loadu_epi16(mask as __mmask32, p.cast());
            _mm512_cvtph_ps(_mm512_castsi512_si256(h))
        }
    }
    #[cfg(target_arch = "x86_64")]
    #[inline(always)]
    unsafe fn store16_masked(p: *mut f16, mask: __mmask16, v: __m512) {
        // SAFETY: this function's contract, which its caller keeps: the CPU has the features it
        // uses (an `IsaToken` proved them) and its pointers stay inside the slices checked before.
        unsafe {
            let h = _mm512_castsi256_si512(_mm512_cvtps_ph::<ROUND>(v));
            _mm512_mask_storeu_epi16(p.cast(), mask as __mmask32, h)
        }
    }
    #[cfg(target_arch = "x86_64")]
    #[inline(always)]
    unsafe fn load8(p: *const f16) -> __m256 {
        // SAFETY: this function's contract, which its caller keeps: the CPU has the features it
        // uses (an `IsaToken` proved them) and its pointers stay inside the slices checked before.
        unsafe { _mm256_cvtph_ps(_mm_loadu_si128(p.cast())) }
    }
    #[cfg(target_arch = "x86_64")]
    #[inline(always)]
    unsafe fn store8(p: *mut f16, v: __m256) {
        // SAFETY: this function's contract, which its caller keeps: the CPU has the features it
        // uses (an `IsaToken` proved them) and its pointers stay inside the slices checked before.
        unsafe { _mm_storeu_si128(p.cast(), _mm256_cvtps_ph::<_MM_FROUND_TO_NEAREST_INT>(v)) }
    }
    #[cfg(target_arch = "x86_64")]
    #[inline(always)]
    unsafe fn widen8(src: *const f16, len: usize, dst: *mut f32, end: *const f16) {
        // SAFETY: this function's contract, which its caller keeps: the CPU has the features it
        // uses (an `IsaToken` proved them) and its pointers stay inside the slices checked before.
        unsafe {
            debug_assert!(len <= BUF);
            for j in (0..len).step_by(8) {
                let v = if j + 8 <= len || end.offset_from(src) as usize >= j + 8 {
                    Self::load8(src.add(j))
                } else {
                    // AVX2 has no 16-bit masked load: copy the tail out first.
                    let mut tail = [f16::ZERO; 8];
                    core::ptr::copy_nonoverlapping(src.add(j), tail.as_mut_ptr(), len - j);
                    Self::load8(tail.as_ptr())
                };
                _mm256_storeu_ps(dst.add(j), v);
            }
        }
    }
}

/// Stored float types the tiles read and write (sealed: f32 and f16).
pub trait FloatElement: Element + Simd {}
impl FloatElement for f32 {}
impl FloatElement for f16 {}

//! Int8 register tiles: asymmetric u8 activations × symmetric i8 weights (one scale per output
//! channel) accumulated exactly in i32, then requantized to u8 with TFLite's fixed-point scheme and a
//! single rounding. Integer arithmetic is exact, so every ISA path is bit-identical to the scalar one.
//!
//! Weights are packed in groups of 4 reduction values per channel (`vpdpbusd`'s operand order): group
//! `g` of a panel is `4·NR` bytes, channel `j`'s 4 bytes at `4·j`. Without VNNI the 4-wide u8×i8 dot is
//! emulated with `vpmaddwd` on even/odd 16-bit lanes (`vpmaddubsw` would saturate).

use super::conv::ConvShape;
use super::isa::{Isa, IsaToken};
use super::microkernel::{check_reach, Reach};
pub use super::microkernel::{Tap, NR};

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
fn output(acc: i32, rq: &Requant, j: usize) -> u8 {
    let lo = if rq.relu { rq.zero[j] } else { 0 };
    rq.zero[j]
        .saturating_add(requantize(acc, rq.multiplier[j], rq.shift[j]))
        .clamp(lo, 255) as u8
}

/// Bytes of the int8 panels for `shape`.
pub const fn packed_int8_len(shape: &ConvShape) -> usize {
    shape.cout.div_ceil(NR) * shape.taps() * shape.cin * NR
}

/// Packs int8 weights in PyTorch order `[cout][cin][kh][kw]` into panels: for panel `p` (output
/// channels `p·NR..`), tap `t = ky·kw + kx`, input channel `i`, reduction index `k = t·cin + i`, channel `j`:
/// `panels[p·taps·cin·NR + (k/4)·4·NR + 4·j + k%4]`. Requires `cin % 4 == 0` (callers pad channels so
/// that a tap is whole groups). Zero beyond `cout`.
pub fn pack_int8_into(shape: &ConvShape, weight: &[i8], panels: &mut [i8]) {
    let ConvShape {
        cout, cin, kh, kw, ..
    } = *shape;
    assert_eq!(cin % 4, 0, "int8 panels need cin % 4 == 0, got {cin}");
    assert_eq!(
        weight.len(),
        cout * cin * kh * kw,
        "weight size does not match {shape:?}"
    );
    let panel_len = shape.taps() * cin * NR;
    let panels = &mut panels[..packed_int8_len(shape)];
    panels.fill(0);
    for (o, filter) in weight.chunks_exact(cin * kh * kw).enumerate() {
        let (p, j) = (o / NR, o % NR);
        for (i, plane) in filter.chunks_exact(kh * kw).enumerate() {
            for (t, &v) in plane.iter().enumerate() {
                let k = t * cin + i;
                panels[p * panel_len + (k / 4) * 4 * NR + 4 * j + k % 4] = v;
            }
        }
    }
}

/// The zero-point correction of taps inside the image: `out[(p·taps + t)·NR + j] =
/// Σ_i input_zeros[i] · weight[o = p·NR + j][i][t]` (0 for `o ≥ cout`).
pub fn zero_sums_into(shape: &ConvShape, weight: &[i8], input_zeros: &[i32], out: &mut [i32]) {
    let ConvShape {
        cout, cin, kh, kw, ..
    } = *shape;
    let taps = shape.taps();
    assert_eq!(
        weight.len(),
        cout * cin * taps,
        "weight size does not match {shape:?}"
    );
    assert_eq!(
        input_zeros.len(),
        cin,
        "one input zero point per input channel"
    );
    let out = &mut out[..cout.div_ceil(NR) * taps * NR];
    out.fill(0);
    for (o, filter) in weight.chunks_exact(cin * kh * kw).enumerate() {
        let (p, j) = (o / NR, o % NR);
        for (plane, &z) in filter.chunks_exact(taps).zip(input_zeros) {
            for (t, &v) in plane.iter().enumerate() {
                let sum = &mut out[(p * taps + t) * NR + j];
                *sum = sum.wrapping_add(z.wrapping_mul(v as i32));
            }
        }
    }
}

/// One register tile: `m ≤ q_rows_per_tile(isa)` output pixels × `n ≤ NR` channels.
/// `acc_j(i) = bias[j] + Σ_taps Σ_{k<tap.k} input[a_base + tap.a + i·a_step + k] · panel_value(tap.b + k, j)`
/// (wrapping i32), where `panel_value(b + k, j) = panel[b + (k/4)·4·NR + 4·j + k%4]` (`b` a multiple of
/// `4·NR`, `tap.k % 4 == 0`); then `out[out_base + i·out_step + j] = requant(acc_j(i))` for `j < n`.
/// Panels should start on a 64-byte boundary: the VNNI tile loads 64-byte vectors, and split loads
/// cost it about 10%.
pub struct QTile<'a> {
    pub input: &'a [u8],
    pub a_base: isize,
    pub a_step: usize,
    pub taps: &'a [Tap],
    pub panel: &'a [i8],
    /// At least `NR` values (the zero-point correction folded in by the caller).
    pub bias: &'a [i32],
    pub requant: &'a Requant,
    pub out: &'a mut [u8],
    pub out_base: usize,
    pub out_step: usize,
    pub m: usize,
    pub n: usize,
}

/// Pixels per tile for each family: AVX2 keeps 4 rows × 16 channels plus the decoded weights in its 16
/// registers; AVX-512 keeps 8 rows × 32 channels (16 accumulators) with room for the operands.
pub const fn q_rows_per_tile(isa: Isa) -> usize {
    match isa {
        Isa::Scalar | Isa::Avx2 => 4,
        Isa::Avx512 | Isa::Vnni => 8,
    }
}

impl QTile<'_> {
    /// Checks every index the tile will touch and the requantization parameters, so the SIMD tiles
    /// below may use unchecked pointers.
    fn check(&self, mr: usize) {
        let rq = self.requant;
        assert!(
            rq.shift.iter().all(|s| (1..=62).contains(s)),
            "requantization shift outside 1..=62"
        );
        assert!(
            rq.zero.iter().all(|z| (0..=255).contains(z)),
            "output zero point outside 0..=255"
        );
        assert!(
            self.taps
                .iter()
                .all(|t| t.k % 4 == 0 && t.b % (4 * NR) == 0),
            "int8 taps must be whole groups of 4 reduction values"
        );
        check_reach(
            Reach {
                input: self.input.len(),
                panel: self.panel.len(),
                bias: self.bias.len(),
                out: self.out.len(),
            },
            self.taps,
            (self.a_base, self.a_step),
            (self.out_base, self.out_step),
            (self.m, self.n, mr),
        );
    }

    pub fn run(&mut self, isa: IsaToken) {
        self.check(q_rows_per_tile(isa.isa()));
        match isa.isa() {
            Isa::Scalar => self.run_scalar(),
            #[cfg(target_arch = "x86_64")]
            // SAFETY: an `IsaToken` is only made for a family the CPU has, and `check` bounded
            // every pointer the tiles dereference.
            Isa::Avx2 => unsafe { x86::tile_avx2(self) },
            #[cfg(target_arch = "x86_64")]
            // SAFETY: as above.
            Isa::Avx512 => unsafe { x86::tile_avx512(self) },
            #[cfg(target_arch = "x86_64")]
            // SAFETY: as above.
            Isa::Vnni => unsafe { x86::tile_vnni(self) },
            #[cfg(not(target_arch = "x86_64"))]
            _ => self.run_scalar(),
        }
    }

    fn run_scalar(&mut self) {
        for i in 0..self.m {
            let mut acc = [0i32; NR];
            acc.copy_from_slice(&self.bias[..NR]);
            for tap in self.taps {
                let a0 = (self.a_base + tap.a) as usize + i * self.a_step;
                let a = &self.input[a0..a0 + tap.k];
                let b = &self.panel[tap.b..tap.b + tap.k * NR];
                for (a4, group) in a.chunks_exact(4).zip(b.chunks_exact(4 * NR)) {
                    for (acc_j, w4) in acc.iter_mut().zip(group.chunks_exact(4)) {
                        let dot: i32 = a4.iter().zip(w4).map(|(&x, &w)| x as i32 * w as i32).sum();
                        *acc_j = acc_j.wrapping_add(dot);
                    }
                }
            }
            let o = self.out_base + i * self.out_step;
            for (j, dst) in self.out[o..o + self.n].iter_mut().enumerate() {
                *dst = output(acc[j], self.requant, j);
            }
        }
    }
}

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

/// `out[r] = Σ a[i]·rows[r·n + i]` (`n = a.len()`, u8 × u8, no zero points) in wrapping i32 for the
/// `out.len()` rows stored one after the other: one query against consecutive feature vectors. Exact,
/// so every ISA gives the same values; the caller applies the zero points with per-vector sums.
pub fn dot_rows_u8(isa: IsaToken, a: &[u8], rows: &[u8], out: &mut [i32]) {
    assert_eq!(
        rows.len(),
        a.len() * out.len(),
        "rows do not match the query"
    );
    match isa.isa() {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: an `IsaToken` is only made for a family the CPU has; lengths checked.
        Isa::Avx2 => unsafe { x86::dot_rows_avx2(a, rows, out) },
        #[cfg(target_arch = "x86_64")]
        // SAFETY: as above.
        Isa::Avx512 => unsafe { x86::dot_rows_avx512(a, rows, out) },
        #[cfg(target_arch = "x86_64")]
        // SAFETY: as above.
        Isa::Vnni => unsafe { x86::dot_rows_vnni(a, rows, out) },
        _ => {
            for (o, row) in out.iter_mut().zip(rows.chunks_exact(a.len().max(1))) {
                *o = raw_sums_scalar(a, row).ab;
            }
        }
    }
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
    use super::{raw_sums_scalar, QTile, RawSums, Requant, NR};
    use crate::kernels::isa::Isa;
    use std::arch::x86_64::*;

    /// Lane mask of the `n` valid channels among the 16 of vector `v`.
    fn lanes(n: usize, v: usize) -> __mmask16 {
        let valid = n.saturating_sub(16 * v).min(16);
        ((1u32 << valid) - 1) as __mmask16
    }

    /// Input pointers of one tap's rows; rows past `m` repeat the last valid row (wasted work, but no
    /// out-of-bounds read).
    ///
    /// SAFETY (caller): `QTile::check` passed for this tile.
    unsafe fn rows<const MR: usize>(t: &QTile, tap: &super::Tap) -> [*const u8; MR] {
        // SAFETY: this function's contract, which its caller keeps: the CPU has the features it
        // uses (an `IsaToken` proved them) and its pointers stay inside the slices checked before.
        unsafe {
            let origin = t.input.as_ptr().offset(t.a_base + tap.a);
            core::array::from_fn(|i| origin.add(i.min(t.m - 1) * t.a_step))
        }
    }

    /// The 4 input bytes of one reduction group, broadcast to every 32-bit lane.
    #[inline(always)]
    unsafe fn group(row: *const u8, k: usize) -> i32 {
        // SAFETY: this function's contract, which its caller keeps: the CPU has the features it
        // uses (an `IsaToken` proved them) and its pointers stay inside the slices checked before.
        unsafe { row.add(k).cast::<i32>().read_unaligned() }
    }

    // ---- AVX-512 ----

    /// One 16-channel vector's output stage, prepared once per tile. The 64-bit products and shifts
    /// work on the even 32-bit lanes, so the odd lanes' multipliers and shift counts are moved down.
    struct Stage512 {
        m: [__m512i; 2],
        s: [__m512i; 2],
        round: [__m512i; 2],
        zero: __m512i,
        lo: __m512i,
    }

    #[target_feature(enable = "avx512f,avx512bw")]
    #[inline]
    unsafe fn stage_512(rq: &Requant, c: usize) -> Stage512 {
        // SAFETY: this function's contract, which its caller keeps: the CPU has the features it
        // uses (an `IsaToken` proved them) and its pointers stay inside the slices checked before.
        unsafe {
            let m = _mm512_loadu_si512(rq.multiplier.as_ptr().add(c).cast());
            let s = _mm512_loadu_si512(rq.shift.as_ptr().add(c).cast());
            let zero = _mm512_loadu_si512(rq.zero.as_ptr().add(c).cast());
            let s = [
                _mm512_and_si512(s, _mm512_set1_epi64(0xffff_ffff)),
                _mm512_srli_epi64(s, 32),
            ];
            let one = _mm512_set1_epi64(1);
            Stage512 {
                m: [m, _mm512_srli_epi64(m, 32)],
                s,
                round: s.map(|s| _mm512_sllv_epi64(one, _mm512_sub_epi64(s, one))),
                zero,
                lo: if rq.relu {
                    zero
                } else {
                    _mm512_setzero_si512()
                },
            }
        }
    }

    /// `(x · m + 2^(s−1)) >> s` on the even 32-bit lanes of `x` (lane half `h` of the stage), clamped
    /// to ±256: beyond that every zero point in 0..=255 saturates the same way, and the low 32 bits of
    /// each 64-bit lane are the clamped value.
    #[target_feature(enable = "avx512f,avx512bw")]
    #[inline]
    unsafe fn scale_even_512(x: __m512i, st: &Stage512, h: usize) -> __m512i {
        let sum = _mm512_add_epi64(_mm512_mul_epi32(x, st.m[h]), st.round[h]);
        let y = _mm512_srav_epi64(sum, st.s[h]);
        _mm512_min_epi64(
            _mm512_max_epi64(y, _mm512_set1_epi64(-256)),
            _mm512_set1_epi64(256),
        )
    }

    /// Requantizes 16 accumulators and stores the lanes in `mask` as u8.
    #[target_feature(enable = "avx512f,avx512bw")]
    #[inline]
    unsafe fn store_512(acc: __m512i, st: &Stage512, dst: *mut u8, mask: __mmask16) {
        // SAFETY: this function's contract, which its caller keeps: the CPU has the features it
        // uses (an `IsaToken` proved them) and its pointers stay inside the slices checked before.
        unsafe {
            let even = scale_even_512(acc, st, 0);
            let odd = scale_even_512(_mm512_srli_epi64(acc, 32), st, 1);
            let y = _mm512_mask_blend_epi32(0xaaaa, even, _mm512_slli_epi64(odd, 32));
            let v = _mm512_min_epi32(
                _mm512_max_epi32(_mm512_add_epi32(y, st.zero), st.lo),
                _mm512_set1_epi32(255),
            );
            _mm512_mask_cvtepi32_storeu_epi8(dst.cast(), mask, v);
        }
    }

    /// Requantizes and stores the first `m` rows of a tile's accumulators.
    #[target_feature(enable = "avx512f,avx512bw")]
    #[inline]
    unsafe fn store_rows_512(t: &mut QTile, acc: &[[__m512i; 2]]) {
        // SAFETY: this function's contract, which its caller keeps: the CPU has the features it
        // uses (an `IsaToken` proved them) and its pointers stay inside the slices checked before.
        unsafe {
            let out = t.out.as_mut_ptr();
            for v in 0..2 {
                if 16 * v >= t.n {
                    break;
                }
                let stage = stage_512(t.requant, 16 * v);
                for (i, row) in acc.iter().enumerate().take(t.m) {
                    let o = out.add(t.out_base + i * t.out_step + 16 * v);
                    store_512(row[v], &stage, o, lanes(t.n, v));
                }
            }
        }
    }

    #[target_feature(enable = "avx512f,avx512bw")]
    #[inline]
    unsafe fn bias_512(t: &QTile) -> [__m512i; 2] {
        // SAFETY: this function's contract, which its caller keeps: the CPU has the features it
        // uses (an `IsaToken` proved them) and its pointers stay inside the slices checked before.
        unsafe { core::array::from_fn(|v| _mm512_loadu_si512(t.bias.as_ptr().add(16 * v).cast())) }
    }

    /// AVX-512 without VNNI: the 4-wide u8×i8 dot as two exact `vpmaddwd` on the even bytes (0, 2) and
    /// the odd bytes (1, 3) of each group, zero-extended (inputs) and sign-extended (weights) to 16 bits.
    #[target_feature(enable = "avx512f,avx512bw")]
    pub unsafe fn tile_avx512(t: &mut QTile) {
        // SAFETY: this function's contract, which its caller keeps: the CPU has the features it
        // uses (an `IsaToken` proved them) and its pointers stay inside the slices checked before.
        unsafe {
            const MR: usize = super::q_rows_per_tile(Isa::Avx512);
            let low_bytes = _mm512_set1_epi16(0x00ff);
            let mut acc = [bias_512(t); MR];
            for tap in t.taps {
                let rows = rows::<MR>(t, tap);
                let mut b = t.panel.as_ptr().add(tap.b);
                let mut k = 0;
                while k < tap.k {
                    let w: [__m512i; 2] =
                        core::array::from_fn(|v| _mm512_loadu_si512(b.add(64 * v).cast()));
                    let w_even = w.map(|x| _mm512_srai_epi16(_mm512_slli_epi16(x, 8), 8));
                    let w_odd = w.map(|x| _mm512_srai_epi16(x, 8));
                    b = b.add(4 * NR);
                    for i in 0..MR {
                        let a = _mm512_set1_epi32(group(rows[i], k));
                        let a_even = _mm512_and_si512(a, low_bytes);
                        let a_odd = _mm512_srli_epi16(a, 8);
                        for v in 0..2 {
                            let dot = _mm512_add_epi32(
                                _mm512_madd_epi16(a_even, w_even[v]),
                                _mm512_madd_epi16(a_odd, w_odd[v]),
                            );
                            acc[i][v] = _mm512_add_epi32(acc[i][v], dot);
                        }
                    }
                    k += 4;
                }
            }
            store_rows_512(t, &acc);
        }
    }

    /// AVX-512 VNNI: one `vpdpbusd` per 16 channels and group of 4 reduction values.
    #[target_feature(enable = "avx512f,avx512bw,avx512vnni")]
    pub unsafe fn tile_vnni(t: &mut QTile) {
        // SAFETY: this function's contract, which its caller keeps: the CPU has the features it
        // uses (an `IsaToken` proved them) and its pointers stay inside the slices checked before.
        unsafe {
            const MR: usize = super::q_rows_per_tile(Isa::Vnni);
            let mut acc = [bias_512(t); MR];
            for tap in t.taps {
                let rows = rows::<MR>(t, tap);
                let mut b = t.panel.as_ptr().add(tap.b);
                let mut k = 0;
                while k < tap.k {
                    let w0 = _mm512_loadu_si512(b.cast());
                    let w1 = _mm512_loadu_si512(b.add(64).cast());
                    b = b.add(4 * NR);
                    for i in 0..MR {
                        let a = _mm512_set1_epi32(group(rows[i], k));
                        acc[i][0] = _mm512_dpbusd_epi32(acc[i][0], a, w0);
                        acc[i][1] = _mm512_dpbusd_epi32(acc[i][1], a, w1);
                    }
                    k += 4;
                }
            }
            store_rows_512(t, &acc);
        }
    }

    // ---- AVX2 ----

    /// `requant_even_512` on 4 lanes. AVX2 has no 64-bit arithmetic shift: `x + 2^62` is non-negative
    /// (|x · m| < 2^62) and below 2^64, so its logical shift is `floor(x / 2^s) + 2^(62−s)` exactly.
    #[target_feature(enable = "avx2,fma")]
    #[inline]
    unsafe fn requant_even_256(x: __m256i, m: __m256i, s: __m256i) -> __m256i {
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

    /// Requantized codes (as i32 lanes) of the 8 accumulators of channels `c..c + 8`.
    #[target_feature(enable = "avx2,fma")]
    #[inline]
    unsafe fn requant_256(acc: __m256i, rq: &Requant, c: usize) -> __m256i {
        // SAFETY: this function's contract, which its caller keeps: the CPU has the features it
        // uses (an `IsaToken` proved them) and its pointers stay inside the slices checked before.
        unsafe {
            let m = _mm256_loadu_si256(rq.multiplier.as_ptr().add(c).cast());
            let s = _mm256_loadu_si256(rq.shift.as_ptr().add(c).cast());
            let zero = _mm256_loadu_si256(rq.zero.as_ptr().add(c).cast());
            let lo = if rq.relu {
                zero
            } else {
                _mm256_setzero_si256()
            };
            let s_even = _mm256_and_si256(s, _mm256_set1_epi64x(0xffff_ffff));
            let even = requant_even_256(acc, m, s_even);
            let odd = requant_even_256(
                _mm256_srli_epi64(acc, 32),
                _mm256_srli_epi64(m, 32),
                _mm256_srli_epi64(s, 32),
            );
            let y = _mm256_blend_epi32(even, _mm256_slli_epi64(odd, 32), 0b1010_1010);
            _mm256_min_epi32(
                _mm256_max_epi32(_mm256_add_epi32(y, zero), lo),
                _mm256_set1_epi32(255),
            )
        }
    }

    /// AVX2: the same even/odd `vpmaddwd` emulation as `tile_avx512`, the panel done as two
    /// 16-channel halves so that 8 accumulators and 4 decoded weight vectors fit in 16 registers.
    #[target_feature(enable = "avx2,fma")]
    pub unsafe fn tile_avx2(t: &mut QTile) {
        // SAFETY: this function's contract, which its caller keeps: the CPU has the features it
        // uses (an `IsaToken` proved them) and its pointers stay inside the slices checked before.
        unsafe {
            const MR: usize = super::q_rows_per_tile(Isa::Avx2);
            let low_bytes = _mm256_set1_epi16(0x00ff);
            let out = t.out.as_mut_ptr();
            for half in 0..NR / 16 {
                let col = 16 * half;
                if col >= t.n {
                    break;
                }
                let n_here = (t.n - col).min(16);
                let bias: [__m256i; 2] = core::array::from_fn(|v| {
                    _mm256_loadu_si256(t.bias.as_ptr().add(col + 8 * v).cast())
                });
                let mut acc = [bias; MR];
                for tap in t.taps {
                    let rows = rows::<MR>(t, tap);
                    // Channel j's 4 bytes sit at 4·j of each group.
                    let mut b = t.panel.as_ptr().add(tap.b + 4 * col);
                    let mut k = 0;
                    while k < tap.k {
                        let w: [__m256i; 2] =
                            core::array::from_fn(|v| _mm256_loadu_si256(b.add(32 * v).cast()));
                        let w_even = w.map(|x| _mm256_srai_epi16(_mm256_slli_epi16(x, 8), 8));
                        let w_odd = w.map(|x| _mm256_srai_epi16(x, 8));
                        b = b.add(4 * NR);
                        for i in 0..MR {
                            let a = _mm256_set1_epi32(group(rows[i], k));
                            let a_even = _mm256_and_si256(a, low_bytes);
                            let a_odd = _mm256_srli_epi16(a, 8);
                            for v in 0..2 {
                                let dot = _mm256_add_epi32(
                                    _mm256_madd_epi16(a_even, w_even[v]),
                                    _mm256_madd_epi16(a_odd, w_odd[v]),
                                );
                                acc[i][v] = _mm256_add_epi32(acc[i][v], dot);
                            }
                        }
                        k += 4;
                    }
                }
                for (i, row) in acc.iter().enumerate().take(t.m) {
                    let lo8 = requant_256(row[0], t.requant, col);
                    let hi8 = requant_256(row[1], t.requant, col + 8);
                    // packs interleaves 128-bit lanes; the permute restores channel order before the byte pack.
                    let words =
                        _mm256_permute4x64_epi64(_mm256_packs_epi32(lo8, hi8), 0b11_01_10_00);
                    let bytes = _mm_packus_epi16(
                        _mm256_castsi256_si128(words),
                        _mm256_extracti128_si256(words, 1),
                    );
                    let o = out.add(t.out_base + i * t.out_step + col);
                    if n_here == 16 {
                        _mm_storeu_si128(o.cast(), bytes);
                    } else {
                        let mut tmp = [0u8; 16];
                        _mm_storeu_si128(tmp.as_mut_ptr().cast(), bytes);
                        core::ptr::copy_nonoverlapping(tmp.as_ptr(), o, n_here);
                    }
                }
            }
        }
    }

    // ---- dot_rows_u8 ----

    #[target_feature(enable = "avx512f,avx512bw")]
    pub unsafe fn dot_rows_avx512(a: &[u8], rows: &[u8], out: &mut [i32]) {
        // SAFETY: this function's contract, which its caller keeps: the CPU has the features it
        // uses (an `IsaToken` proved them) and its pointers stay inside the slices checked before.
        unsafe { dot_rows_512::<false>(a, rows, out) }
    }

    #[target_feature(enable = "avx512f,avx512bw,avx512vnni")]
    pub unsafe fn dot_rows_vnni(a: &[u8], rows: &[u8], out: &mut [i32]) {
        // SAFETY: this function's contract, which its caller keeps: the CPU has the features it
        // uses (an `IsaToken` proved them) and its pointers stay inside the slices checked before.
        unsafe { dot_rows_512::<true>(a, rows, out) }
    }

    /// Rows in groups of up to four sharing the query's loads. Inlined into the two entry points so
    /// the non-VNNI one is compiled without VNNI.
    #[inline(always)]
    unsafe fn dot_rows_512<const VNNI: bool>(a: &[u8], rows: &[u8], out: &mut [i32]) {
        // SAFETY: this function's contract, which its caller keeps: the CPU has the features it
        // uses (an `IsaToken` proved them) and its pointers stay inside the slices checked before.
        unsafe {
            let n = a.len();
            // `vpdpbusd` multiplies u8 by s8: Σ a·b = Σ a·(b − 128) + 128·Σ a.
            let correction = if VNNI {
                128i32.wrapping_mul(sum_u8(a))
            } else {
                0
            };
            let mut r = 0;
            while r + 4 <= out.len() {
                rows_avx512::<4, VNNI>(a, rows.as_ptr().add(r * n), &mut out[r..r + 4]);
                r += 4;
            }
            while r + 2 <= out.len() {
                rows_avx512::<2, VNNI>(a, rows.as_ptr().add(r * n), &mut out[r..r + 2]);
                r += 2;
            }
            if r < out.len() {
                rows_avx512::<1, VNNI>(a, rows.as_ptr().add(r * n), &mut out[r..r + 1]);
            }
            for o in out.iter_mut() {
                *o = o.wrapping_add(correction);
            }
        }
    }

    fn sum_u8(a: &[u8]) -> i32 {
        a.iter().fold(0i32, |s, &x| s.wrapping_add(x as i32))
    }

    /// SAFETY (caller): `rows` points to `R` rows of `a.len()` bytes; VNNI only where detected.
    #[inline(always)]
    unsafe fn rows_avx512<const R: usize, const VNNI: bool>(
        a: &[u8],
        rows: *const u8,
        out: &mut [i32],
    ) {
        // SAFETY: this function's contract, which its caller keeps: the CPU has the features it
        // uses (an `IsaToken` proved them) and its pointers stay inside the slices checked before.
        unsafe {
            let n = a.len();
            let low_bytes = _mm512_set1_epi16(0x00ff);
            let flip = _mm512_set1_epi8(-128);
            let mut acc = [_mm512_setzero_si512(); R];
            for i in (0..n).step_by(64) {
                let mask = chunk_mask(n, i);
                let va = _mm512_maskz_loadu_epi8(mask, a.as_ptr().add(i).cast());
                let (a_even, a_odd) = (_mm512_and_si512(va, low_bytes), _mm512_srli_epi16(va, 8));
                for (r, acc_r) in acc.iter_mut().enumerate() {
                    let vb = _mm512_maskz_loadu_epi8(mask, rows.add(r * n + i).cast());
                    if VNNI {
                        // Masked tail bytes are a = 0: their (b − 128) adds nothing.
                        *acc_r = _mm512_dpbusd_epi32(*acc_r, va, _mm512_xor_si512(vb, flip));
                    } else {
                        let even = _mm512_madd_epi16(a_even, _mm512_and_si512(vb, low_bytes));
                        let odd = _mm512_madd_epi16(a_odd, _mm512_srli_epi16(vb, 8));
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
    pub unsafe fn dot_rows_avx2(a: &[u8], rows: &[u8], out: &mut [i32]) {
        // SAFETY: this function's contract, which its caller keeps: the CPU has the features it
        // uses (an `IsaToken` proved them) and its pointers stay inside the slices checked before.
        unsafe {
            let n = a.len();
            let mut r = 0;
            while r + 4 <= out.len() {
                rows_avx2::<4>(a, &rows[r * n..(r + 4) * n], &mut out[r..r + 4]);
                r += 4;
            }
            while r + 2 <= out.len() {
                rows_avx2::<2>(a, &rows[r * n..(r + 2) * n], &mut out[r..r + 2]);
                r += 2;
            }
            if r < out.len() {
                rows_avx2::<1>(a, &rows[r * n..(r + 1) * n], &mut out[r..r + 1]);
            }
        }
    }

    #[target_feature(enable = "avx2,fma")]
    #[inline]
    unsafe fn rows_avx2<const R: usize>(a: &[u8], rows: &[u8], out: &mut [i32]) {
        // SAFETY: this function's contract, which its caller keeps: the CPU has the features it
        // uses (an `IsaToken` proved them) and its pointers stay inside the slices checked before.
        unsafe {
            let n = a.len();
            let full = n / 32 * 32;
            let low_bytes = _mm256_set1_epi16(0x00ff);
            let mut acc = [_mm256_setzero_si256(); R];
            for i in (0..full).step_by(32) {
                let va = _mm256_loadu_si256(a.as_ptr().add(i).cast());
                let (a_even, a_odd) = (_mm256_and_si256(va, low_bytes), _mm256_srli_epi16(va, 8));
                for (r, acc_r) in acc.iter_mut().enumerate() {
                    let vb = _mm256_loadu_si256(rows.as_ptr().add(r * n + i).cast());
                    let even = _mm256_madd_epi16(a_even, _mm256_and_si256(vb, low_bytes));
                    let odd = _mm256_madd_epi16(a_odd, _mm256_srli_epi16(vb, 8));
                    *acc_r = _mm256_add_epi32(*acc_r, _mm256_add_epi32(even, odd));
                }
            }
            for (r, (o, acc_r)) in out.iter_mut().zip(acc).enumerate() {
                let mut lanes = [0i32; 8];
                _mm256_storeu_si256(lanes.as_mut_ptr().cast(), acc_r);
                let tail = raw_sums_scalar(&a[full..], &rows[r * n + full..(r + 1) * n]).ab;
                *o = lanes.iter().fold(tail, |s, &x| s.wrapping_add(x));
            }
        }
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

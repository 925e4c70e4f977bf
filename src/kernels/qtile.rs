//! Int8 register tiles: asymmetric u8 activations × symmetric i8 weights (one scale per output
//! channel) accumulated exactly in i32, then requantized to u8 with TFLite's fixed-point scheme and a
//! single rounding. Integer arithmetic is exact, so every ISA path is bit-identical to the scalar one.
//!
//! Weights are packed in groups of 4 reduction values per channel (`vpdpbusd`'s operand order, see
//! `qpack`): group `g` of a panel is `4·NR` bytes, channel `j`'s 4 bytes at `4·j`. Without VNNI the
//! 4-wide u8×i8 dot is emulated with `vpmaddwd` on even/odd 16-bit lanes (`vpmaddubsw` would saturate).
//! The fixed-point output stage is `requant`'s.

use super::isa::{Isa, IsaToken};
use super::requant::{output, Requant};
use super::shape::{check_reach, Reach, Tap, TileRows, NR};

/// A tile of `m` output pixels × `n ≤ NR` channels, run as register tiles of `q_rows_per_tile(isa)` pixels.
/// `acc_j(i) = bias[j] + Σ_taps Σ_{k<tap.k} input[a_base + tap.a + i·a_step + k] · panel_value(tap.b + k, j)`
/// (wrapping i32), where `panel_value(b + k, j) = panel[b + (k/4)·4·NR + 4·j + k%4]` (`b` a multiple of
/// `4·NR`, `tap.k % 4 == 0`); then `out[out_base + i·out_step + j] = requant(acc_j(i))` for `j < n`.
/// Panels should start on a 64-byte boundary: the VNNI tile loads 64-byte vectors, and split loads
/// cost it about 10%.
pub struct QTile<'a> {
    pub input: &'a [u8],
    pub taps: &'a [Tap],
    pub panel: &'a [i8],
    /// At least `NR` values (the zero-point correction folded in by the caller).
    pub bias: &'a [i32],
    pub requant: &'a Requant,
    pub out: &'a mut [u8],
    pub rows: TileRows,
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
    fn check(&self) {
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
        let reach = Reach::of(self.input, self.panel, self.bias, self.out);
        check_reach(reach, self.taps, &self.rows);
    }

    /// Runs the tile, of any number of rows: its bounds are checked once, then it goes as register
    /// tiles of `q_rows_per_tile(isa)` rows one after the other, looped inside the ISA's own function
    /// (as the float tiles do).
    pub fn run(&mut self, isa: IsaToken) {
        self.check();
        match isa.isa() {
            #[cfg(target_arch = "x86_64")]
            // SAFETY: an `IsaToken` is only made for a family the CPU has, and `check` bounded every
            // pointer of the run's rows, which contain each register tile's.
            Isa::Avx2 => unsafe { x86::tiles_avx2(self) },
            #[cfg(target_arch = "x86_64")]
            // SAFETY: as above.
            Isa::Avx512 => unsafe { x86::tiles_avx512(self) },
            #[cfg(target_arch = "x86_64")]
            // SAFETY: as above.
            Isa::Vnni => unsafe { x86::tiles_vnni(self) },
            _ => self.run_scalar(),
        }
    }

    /// This tile restricted to `rows`, one register tile of its run.
    fn part(&mut self, rows: TileRows) -> QTile<'_> {
        QTile {
            out: &mut *self.out,
            rows,
            ..*self
        }
    }

    fn run_scalar(&mut self) {
        for i in 0..self.rows.m {
            let mut acc = [0i32; NR];
            acc.copy_from_slice(&self.bias[..NR]);
            for tap in self.taps {
                let a0 = (self.rows.a_base + tap.a) as usize + i * self.rows.a_step;
                let a = &self.input[a0..a0 + tap.k];
                let b = &self.panel[tap.b..tap.b + tap.k * NR];
                for (a4, group) in a.chunks_exact(4).zip(b.chunks_exact(4 * NR)) {
                    for (acc_j, w4) in acc.iter_mut().zip(group.chunks_exact(4)) {
                        let dot: i32 = a4.iter().zip(w4).map(|(&x, &w)| x as i32 * w as i32).sum();
                        *acc_j = acc_j.wrapping_add(dot);
                    }
                }
            }
            let o = self.rows.out_base + i * self.rows.out_step;
            for (j, dst) in self.out[o..o + self.rows.n].iter_mut().enumerate() {
                *dst = output(acc[j], self.requant, j);
            }
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use super::{QTile, Requant, NR};
    use crate::kernels::isa::Isa;
    use crate::kernels::requant::x86::store_codes_256;
    use crate::kernels::shape::lanes;
    use std::arch::x86_64::*;

    /// Input pointers of one tap's rows; rows past `m` repeat the last valid row (wasted work, but no
    /// out-of-bounds read).
    ///
    /// SAFETY (caller): `QTile::check` passed for this tile.
    unsafe fn rows<const MR: usize>(t: &QTile, tap: &super::Tap) -> [*const u8; MR] {
        // SAFETY: this function's contract, which its caller keeps: the CPU has the features it
        // uses (an `IsaToken` proved them) and its pointers stay inside the slices checked before.
        unsafe {
            let origin = t.input.as_ptr().offset(t.rows.a_base + tap.a);
            core::array::from_fn(|i| origin.add(i.min(t.rows.m - 1) * t.rows.a_step))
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
                if 16 * v >= t.rows.n {
                    break;
                }
                let stage = stage_512(t.requant, 16 * v);
                for (i, row) in acc.iter().enumerate().take(t.rows.m) {
                    let o = out.add(t.rows.out_base + i * t.rows.out_step + 16 * v);
                    store_512(row[v], &stage, o, lanes(t.rows.n, v));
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

    /// `tile_avx512` on each register tile of the run.
    #[target_feature(enable = "avx512f,avx512bw")]
    pub unsafe fn tiles_avx512(t: &mut QTile) {
        for rows in t.rows.register_tiles(super::q_rows_per_tile(Isa::Avx512)) {
            // SAFETY: this function's contract, which its caller keeps: the CPU has the features it
            // uses, and the run's checked bounds contain every register tile's.
            unsafe { tile_avx512(&mut t.part(rows)) }
        }
    }

    /// AVX-512 without VNNI: the 4-wide u8×i8 dot as two exact `vpmaddwd` on the even bytes (0, 2) and
    /// the odd bytes (1, 3) of each group, zero-extended (inputs) and sign-extended (weights) to 16 bits.
    #[target_feature(enable = "avx512f,avx512bw")]
    unsafe fn tile_avx512(t: &mut QTile) {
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

    /// `tile_vnni` on each register tile of the run.
    #[target_feature(enable = "avx512f,avx512bw,avx512vnni")]
    pub unsafe fn tiles_vnni(t: &mut QTile) {
        for rows in t.rows.register_tiles(super::q_rows_per_tile(Isa::Vnni)) {
            // SAFETY: this function's contract, which its caller keeps: the CPU has the features it
            // uses, and the run's checked bounds contain every register tile's.
            unsafe { tile_vnni(&mut t.part(rows)) }
        }
    }

    /// AVX-512 VNNI: one `vpdpbusd` per 16 channels and group of 4 reduction values.
    #[target_feature(enable = "avx512f,avx512bw,avx512vnni")]
    unsafe fn tile_vnni(t: &mut QTile) {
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

    /// `tile_avx2` on each register tile of the run.
    #[target_feature(enable = "avx2,fma")]
    pub unsafe fn tiles_avx2(t: &mut QTile) {
        for rows in t.rows.register_tiles(super::q_rows_per_tile(Isa::Avx2)) {
            // SAFETY: this function's contract, which its caller keeps: the CPU has the features it
            // uses, and the run's checked bounds contain every register tile's.
            unsafe { tile_avx2(&mut t.part(rows)) }
        }
    }

    /// AVX2: the same even/odd `vpmaddwd` emulation as `tile_avx512`, the panel done as two
    /// 16-channel halves so that 8 accumulators and 4 decoded weight vectors fit in 16 registers.
    #[target_feature(enable = "avx2,fma")]
    unsafe fn tile_avx2(t: &mut QTile) {
        // SAFETY: this function's contract, which its caller keeps: the CPU has the features it
        // uses (an `IsaToken` proved them) and its pointers stay inside the slices checked before.
        unsafe {
            const MR: usize = super::q_rows_per_tile(Isa::Avx2);
            let low_bytes = _mm256_set1_epi16(0x00ff);
            let out = t.out.as_mut_ptr();
            for half in 0..NR / 16 {
                let col = 16 * half;
                if col >= t.rows.n {
                    break;
                }
                let n_here = (t.rows.n - col).min(16);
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
                for (i, row) in acc.iter().enumerate().take(t.rows.m) {
                    let o = out.add(t.rows.out_base + i * t.rows.out_step + col);
                    store_codes_256(*row, t.requant, col, t.requant.relu, o, n_here);
                }
            }
        }
    }
}

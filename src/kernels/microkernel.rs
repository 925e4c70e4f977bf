//! Register-tiled multiply-accumulate tiles, the inner loop of every convolution and matrix product.
//!
//! A tile computes `m ≤ MR` output pixels × `n ≤ NR` output channels:
//! `out[i][j] = (accumulate ? out[i][j] : bias[j]) + Σ_taps Σ_k input[a_base + tap.a + i·a_step + k] · panel[tap.b + k·NR + j]`,
//! optionally followed by ReLU. The scalar tile is the specification; the AVX2 and AVX-512 tiles compute
//! the same sums in the same order, with fused multiply-adds where the scalar tile rounds the product
//! first (so they agree to float rounding, not bit for bit).
//!
//! Inputs, panels and outputs are stored as f32 or f16 (`FloatElement`); arithmetic is always f32. A tile
//! decodes what it reads, accumulates in f32 and encodes each output once (f16: round to nearest even).

use super::element::Quant;
use super::isa::{Isa, IsaToken};
use super::shape::{check_reach, Reach, Tap, TileRows, NR};
use super::simd::FloatElement;

pub struct Tile<'a, T: FloatElement> {
    pub input: &'a [T],
    pub taps: &'a [Tap],
    pub panel: &'a [T],
    pub bias: &'a [f32],
    pub out: &'a mut [T],
    pub rows: TileRows,
    /// Start from the values already in `out` (a later block of the reduction) instead of `bias`.
    pub accumulate: bool,
    pub relu: bool,
}

/// Pixels per tile for each family (what fits the register file beside NR channels).
pub const fn rows_per_tile(isa: Isa) -> usize {
    match isa {
        Isa::Scalar => 4,
        Isa::Avx2 => 6,
        Isa::Avx512 | Isa::Vnni => 8,
    }
}

impl<T: FloatElement> Tile<'_, T> {
    /// Checks every index the tile will touch, so the SIMD tiles below may use unchecked pointers.
    fn check(&self) {
        let reach = Reach::of(self.input, self.panel, self.bias, self.out);
        check_reach(reach, self.taps, &self.rows);
    }

    /// Runs the tile, of any number of rows: its bounds are checked once, then f16 on AVX-512 goes
    /// through `x86::wide_avx512` (weight blocks widened once for the whole run) and everything else as
    /// register tiles of `rows_per_tile(isa)` rows one after the other, looped inside the ISA's own
    /// function (a dispatch and call per register tile cost about 1% of an f32 frame).
    pub fn run(&mut self, isa: IsaToken) {
        self.check();
        match isa.isa() {
            #[cfg(target_arch = "x86_64")]
            // SAFETY: an `IsaToken` is only made for a family the CPU has (AVX2's includes F16C), and `check` bounded every pointer of the run's rows, which contain each register tile's.
            Isa::Avx2 => unsafe { x86::tiles_avx2(self) },
            #[cfg(target_arch = "x86_64")]
            // SAFETY: as above.
            Isa::Avx512 | Isa::Vnni if T::WIDE && self.rows.m > rows_per_tile(Isa::Avx512) => unsafe {
                x86::wide_avx512(self)
            },
            #[cfg(target_arch = "x86_64")]
            // SAFETY: as above.
            Isa::Avx512 | Isa::Vnni => unsafe { x86::tiles_avx512(self) },
            _ => self.run_scalar(),
        }
    }

    /// This tile restricted to `rows`, one register tile of its run.
    fn part(&mut self, rows: TileRows) -> Tile<'_, T> {
        Tile {
            out: &mut *self.out,
            rows,
            ..*self
        }
    }

    fn run_scalar(&mut self) {
        let q = Quant::IDENTITY;
        for i in 0..self.rows.m {
            let o = self.rows.out_base + i * self.rows.out_step;
            let mut acc = [0f32; NR];
            if self.accumulate {
                for (acc_j, v) in acc.iter_mut().zip(&self.out[o..o + self.rows.n]) {
                    *acc_j = v.decode(q);
                }
            } else {
                acc.copy_from_slice(&self.bias[..NR]);
            }
            for tap in self.taps {
                let a0 = (self.rows.a_base + tap.a) as usize + i * self.rows.a_step;
                let a = &self.input[a0..a0 + tap.k];
                let b = &self.panel[tap.b..tap.b + tap.k * NR];
                for (av, row) in a.iter().zip(b.chunks_exact(NR)) {
                    let av = av.decode(q);
                    for (acc_j, b_j) in acc.iter_mut().zip(row) {
                        *acc_j += av * b_j.decode(q);
                    }
                }
            }
            for (dst, v) in self.out[o..o + self.rows.n].iter_mut().zip(acc) {
                *dst = T::encode(if self.relu { v.max(0.0) } else { v }, q);
            }
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use super::{FloatElement, Tile};
    use crate::kernels::shape::{blocked, lanes, Tap, NR};
    use crate::kernels::simd::{Simd, BUF};
    use core::mem::MaybeUninit;
    use std::arch::x86_64::*;
    use tinyvec::ArrayVec;

    const MR512: usize = super::rows_per_tile(super::Isa::Avx512);
    const MR256: usize = super::rows_per_tile(super::Isa::Avx2);
    const V: usize = NR / 16;
    /// Reduction length of one weight block of the wide tile: its panel rows widened to f32
    /// (`KC × NR`, 16 KiB) stay in L1 beside the chunk's partial sums.
    const KC: usize = 128;
    /// Pixels per chunk of the wide tile when the reduction takes several blocks: their f32 partial sums
    /// (`CP × NR`, 16 KiB) wait on the stack between blocks. A multiple of the tile height.
    const CP: usize = 128;
    /// Pieces one block may gather (a block closes early past this many).
    const MAXP: usize = 64;

    /// f32 pointers to reduction values `k0..k0 + len` of the tile's `m` rows (`a_step` apart): in
    /// place for f32, widened into `buf` (a row per tile row) for f16, so the FMA loops broadcast f32
    /// scalars either way instead of converting one activation per multiply. The `MR` rows are widened
    /// together (rows past `m` widen the last valid row again), a vector of each row per step: more
    /// independent conversions and one loop for all rows.
    #[inline(always)]
    unsafe fn rows16<T: FloatElement, const MR: usize>(
        origin: *const T,
        m: usize,
        a_step: usize,
        k0: usize,
        len: usize,
        buf: *mut f32,
    ) -> [*const f32; MR] {
        // SAFETY: this function's contract, which its caller keeps: the CPU has the features it
        // uses (an `IsaToken` proved them) and its pointers stay inside the slices checked before.
        unsafe {
            let src: [*const T; MR] =
                core::array::from_fn(|i| origin.add(i.min(m - 1) * a_step + k0));
            if T::CHUNK == usize::MAX {
                return src.map(|p| p.cast());
            }
            let full = len & !15;
            for j in (0..full).step_by(16) {
                for (i, p) in src.iter().enumerate() {
                    _mm512_storeu_ps(buf.add(i * BUF + j), T::load16(p.add(j)));
                }
            }
            if full < len {
                let mask = ((1u32 << (len - full)) - 1) as __mmask16;
                for (i, p) in src.iter().enumerate() {
                    let v = T::load16_masked(p.add(full), mask);
                    _mm512_storeu_ps(buf.add(i * BUF + full), v);
                }
            }
            core::array::from_fn(|i| buf.add(i * BUF).cast_const())
        }
    }

    /// `acc[i] += Σ_taps Σ_k input[a_base + tap.a + i·a_step + k] · panel[tap.b + k·NR ..]` for the
    /// `m` rows, with panel rows stored as `W`: the tile's own panel, or a block widened to f32.
    #[inline(always)]
    #[allow(clippy::too_many_arguments)]
    unsafe fn reduce512<T: FloatElement, W: Simd, const MR: usize>(
        acc: &mut [[__m512; V]; MR],
        input: *const T,
        a_base: isize,
        a_step: usize,
        m: usize,
        taps: &[Tap],
        panel: *const W,
        buf: *mut f32,
    ) {
        // SAFETY: this function's contract, which its caller keeps: the CPU has the features it
        // uses (an `IsaToken` proved them) and its pointers stay inside the slices checked before.
        unsafe {
            for tap in taps {
                let origin = input.offset(a_base + tap.a);
                let mut b = panel.add(tap.b);
                for k0 in (0..tap.k).step_by(T::CHUNK) {
                    let len = (tap.k - k0).min(T::CHUNK);
                    let rows = rows16::<T, MR>(origin, m, a_step, k0, len, buf);
                    for k in 0..len {
                        // One conversion per 16 f16 weights, shared by the MR rows.
                        let bv: [__m512; V] = core::array::from_fn(|v| W::load16(b.add(16 * v)));
                        b = b.add(NR);
                        for i in 0..MR {
                            let a = _mm512_set1_ps(*rows[i].add(k));
                            for v in 0..V {
                                acc[i][v] = _mm512_fmadd_ps(a, bv[v], acc[i][v]);
                            }
                        }
                    }
                }
            }
        }
    }

    /// Loads `m` rows (`step` apart from `o`) of `acc` from stored values.
    #[inline(always)]
    unsafe fn load_rows<T: Simd, const MR: usize>(
        acc: &mut [[__m512; V]; MR],
        o: *const T,
        step: usize,
        m: usize,
        masks: &[__mmask16; V],
    ) {
        // SAFETY: this function's contract, which its caller keeps: the CPU has the features it
        // uses (an `IsaToken` proved them) and its pointers stay inside the slices checked before.
        unsafe {
            for (i, row) in acc.iter_mut().enumerate().take(m) {
                for v in 0..V {
                    row[v] = T::load16_masked(o.add(i * step + 16 * v), masks[v]);
                }
            }
        }
    }

    /// Stores `m` rows of `acc` (`step` apart from `o`), after ReLU if `relu`.
    #[inline(always)]
    unsafe fn store_rows<T: Simd, const MR: usize>(
        acc: &[[__m512; V]; MR],
        o: *mut T,
        step: usize,
        m: usize,
        masks: &[__mmask16; V],
        relu: bool,
    ) {
        // SAFETY: this function's contract, which its caller keeps: the CPU has the features it
        // uses (an `IsaToken` proved them) and its pointers stay inside the slices checked before.
        unsafe {
            let zero = _mm512_setzero_ps();
            for (i, row) in acc.iter().enumerate().take(m) {
                for v in 0..V {
                    let value = if relu {
                        _mm512_max_ps(row[v], zero)
                    } else {
                        row[v]
                    };
                    T::store16_masked(o.add(i * step + 16 * v), masks[v], value);
                }
            }
        }
    }

    #[target_feature(enable = "avx512f,avx512bw")]
    unsafe fn tile_avx512<T: FloatElement>(t: &mut Tile<T>) {
        // SAFETY: this function's contract, which its caller keeps: the CPU has the features it
        // uses (an `IsaToken` proved them) and its pointers stay inside the slices checked before.
        unsafe {
            let out = t.out.as_mut_ptr().add(t.rows.out_base);
            let masks: [__mmask16; V] = core::array::from_fn(|v| lanes(t.rows.n, v));
            let bias: [__m512; V] =
                core::array::from_fn(|v| _mm512_loadu_ps(t.bias.as_ptr().add(16 * v)));
            let mut acc = [bias; MR512];
            if t.accumulate {
                load_rows(&mut acc, out, t.rows.out_step, t.rows.m, &masks);
            }
            let mut buf = MaybeUninit::<[[f32; BUF]; MR512]>::uninit();
            let (input, panel) = (t.input.as_ptr(), t.panel.as_ptr());
            let buf = buf.as_mut_ptr().cast();
            reduce512(
                &mut acc,
                input,
                t.rows.a_base,
                t.rows.a_step,
                t.rows.m,
                t.taps,
                panel,
                buf,
            );
            store_rows(&acc, out, t.rows.out_step, t.rows.m, &masks, t.relu);
        }
    }

    /// `tile_avx512` on each register tile of the run.
    #[target_feature(enable = "avx512f,avx512bw")]
    pub unsafe fn tiles_avx512<T: FloatElement>(t: &mut Tile<T>) {
        for rows in t.rows.register_tiles(MR512) {
            // SAFETY: this function's contract, which its caller keeps: the CPU has the features it
            // uses, and the run's checked bounds contain every register tile's.
            unsafe { tile_avx512(&mut t.part(rows)) }
        }
    }

    /// A tile of any height `m` (a run of output pixels `a_step` apart), done as register tiles of
    /// `MR512` rows. The reduction is split into blocks of at most `KC`; each block's panel rows are
    /// widened to f32 once for a chunk of up to `CP` pixels and then read by all its register tiles, so
    /// the weights neither leave L1 nor are converted per tile. Between blocks, partial sums wait in an
    /// f32 buffer (never rounded to the stored type); the output is written once, after the last block.
    #[target_feature(enable = "avx512f,avx512bw")]
    pub unsafe fn wide_avx512<T: FloatElement>(t: &mut Tile<T>) {
        // SAFETY: this function's contract, which its caller keeps: the CPU has the features it
        // uses (an `IsaToken` proved them) and its pointers stay inside the slices checked before.
        unsafe {
            let out = t.out.as_mut_ptr().add(t.rows.out_base);
            let (input, panel) = (t.input.as_ptr(), t.panel.as_ptr());
            let masks: [__mmask16; V] = core::array::from_fn(|v| lanes(t.rows.n, v));
            let all = [!0 as __mmask16; V];
            let bias: [__m512; V] =
                core::array::from_fn(|v| _mm512_loadu_ps(t.bias.as_ptr().add(16 * v)));
            let mut buf = MaybeUninit::<[[f32; BUF]; MR512]>::uninit();
            let buf: *mut f32 = buf.as_mut_ptr().cast();
            let mut wbuf = MaybeUninit::<[f32; KC * NR]>::uninit();
            let wbuf: *mut f32 = wbuf.as_mut_ptr().cast();
            let mut part = MaybeUninit::<[f32; CP * NR]>::uninit();
            let part: *mut f32 = part.as_mut_ptr().cast();
            let total: usize = t.taps.iter().map(|tap| tap.k).sum();
            // One block: its weights are widened once for the whole run and no partial sums are kept.
            let chunk = if total <= KC && t.taps.len() <= MAXP {
                t.rows.m
            } else {
                CP
            };
            for c0 in (0..t.rows.m).step_by(chunk) {
                let cm = (t.rows.m - c0).min(chunk);
                let a_base = t.rows.a_base + (c0 * t.rows.a_step) as isize;
                let o = out.add(c0 * t.rows.out_step);
                let (mut tap_i, mut done, mut first) = (0, 0, true);
                loop {
                    // The next block: pieces of taps totalling at most KC, their panel rows widened into
                    // `wbuf` back to back (each piece's `b` now indexes `wbuf`).
                    let mut pieces = [Tap::default(); MAXP];
                    let (mut np, mut kb) = (0, 0);
                    while tap_i < t.taps.len() && kb < KC && np < MAXP {
                        let tap = t.taps[tap_i];
                        let k = (tap.k - done).min(KC - kb);
                        if k > 0 {
                            let src = panel.add(tap.b + done * NR);
                            for j in (0..k * NR).step_by(16) {
                                _mm512_storeu_ps(wbuf.add(kb * NR + j), T::load16(src.add(j)));
                            }
                            pieces[np] = Tap {
                                a: tap.a + done as isize,
                                b: kb * NR,
                                k,
                            };
                            np += 1;
                        }
                        kb += k;
                        done += k;
                        if done == tap.k {
                            (tap_i, done) = (tap_i + 1, 0);
                        }
                    }
                    let last = tap_i == t.taps.len();
                    let pieces = &pieces[..np];
                    for g in (0..cm).step_by(MR512) {
                        let m = (cm - g).min(MR512);
                        let mut acc = [bias; MR512];
                        if !first {
                            load_rows(&mut acc, part.add(g * NR), NR, m, &all);
                        } else if t.accumulate {
                            load_rows(
                                &mut acc,
                                o.add(g * t.rows.out_step),
                                t.rows.out_step,
                                m,
                                &masks,
                            );
                        }
                        let a = a_base + (g * t.rows.a_step) as isize;
                        reduce512(
                            &mut acc,
                            input,
                            a,
                            t.rows.a_step,
                            m,
                            pieces,
                            wbuf.cast_const(),
                            buf,
                        );
                        if last {
                            let dst = o.add(g * t.rows.out_step);
                            store_rows(&acc, dst, t.rows.out_step, m, &masks, t.relu);
                        } else {
                            store_rows(&acc, part.add(g * NR), NR, m, &all, false);
                        }
                    }
                    if last {
                        break;
                    }
                    first = false;
                }
            }
        }
    }

    /// `tile_avx2` on each register tile of the run; f16's reduction is cut into blocks of at most
    /// `BUF` values once for the run.
    #[target_feature(enable = "avx2,fma,f16c")]
    pub unsafe fn tiles_avx2<T: FloatElement>(t: &mut Tile<T>) {
        let blocks = (T::CHUNK != usize::MAX).then(|| blocked(t.taps, BUF));
        for rows in t.rows.register_tiles(MR256) {
            // SAFETY: as in `tiles_avx512`.
            unsafe { tile_avx2(&mut t.part(rows), blocks.as_ref()) }
        }
    }

    /// f32 values of a row of the AVX2 tile's buffer: a block of `BUF` widened values, the last piece's
    /// final vector possibly reaching 7 past it.
    const ROW256: usize = BUF + 8;

    /// Accumulators of one 16-channel half of the panel, two vectors per row: the 32-channel panel is
    /// done as two halves so that 12 accumulators fit in 16 registers.
    type Half = [[__m256; 2]; MR256];

    /// One register tile: f32 reads its rows in place, f16 widens each of `blocks` (pieces of the
    /// taps, and each block's end) once for both halves.
    #[target_feature(enable = "avx2,fma,f16c")]
    unsafe fn tile_avx2<T: FloatElement>(t: &mut Tile<T>, blocks: Option<&Blocks>) {
        // SAFETY: this function's contract, which its caller keeps: the CPU has the features it
        // uses (an `IsaToken` proved them) and its pointers stay inside the slices checked before.
        unsafe {
            const MR: usize = MR256;
            let (m, a_step) = (t.rows.m, t.rows.a_step);
            let origin = t.input.as_ptr().offset(t.rows.a_base);
            let panel = t.panel.as_ptr();
            let halves = t.rows.n.div_ceil(16);
            let Some((pieces, ends)) = blocks else {
                // f32: the rows are read in place, the whole reduction a half at a time.
                let rows: [*const f32; MR] =
                    core::array::from_fn(|i| origin.add(i.min(m - 1) * a_step).cast());
                for h in 0..halves {
                    let mut half = start_half(t, h);
                    reduce256(&mut half, &rows, t.taps, InPlace, panel.add(16 * h));
                    finish_half(t, h, &half);
                }
                return;
            };
            // f16 (an unused second half starts as a copy of the first and is never stored).
            let mut acc: [Half; NR / 16] =
                core::array::from_fn(|h| start_half(t, h.min(halves - 1)));
            let mut buf = MaybeUninit::<[[f32; ROW256]; MR]>::uninit();
            let buf: *mut f32 = buf.as_mut_ptr().cast();
            let rows: [*const f32; MR] =
                core::array::from_fn(|i| buf.add(i.min(m - 1) * ROW256).cast_const());
            let end = t.input.as_ptr().add(t.input.len());
            let mut start = 0;
            for &block_end in ends {
                let block = &pieces[start..block_end];
                let mut kb = 0;
                for piece in block {
                    for i in 0..m {
                        let src = origin.offset(piece.a).add(i * a_step);
                        T::widen8(src, piece.k, buf.add(i * ROW256 + kb), end);
                    }
                    kb += piece.k;
                }
                for (h, half) in acc.iter_mut().enumerate().take(halves) {
                    reduce256_outlined(half, &rows, block, panel.add(16 * h));
                }
                start = block_end;
            }
            for (h, half) in acc.iter().enumerate().take(halves) {
                finish_half(t, h, half);
            }
        }
    }

    /// Half `h`'s accumulators before the reduction: the bias, or the outputs' partial sums.
    #[inline(always)]
    unsafe fn start_half<T: FloatElement>(t: &Tile<T>, h: usize) -> Half {
        // SAFETY: this function's contract, which its caller keeps: the CPU has the features it
        // uses (an `IsaToken` proved them) and its pointers stay inside the slices checked before.
        unsafe {
            let bias = t.bias.as_ptr().add(16 * h);
            let mut half = [[_mm256_loadu_ps(bias), _mm256_loadu_ps(bias.add(8))]; MR256];
            if t.accumulate {
                let out = t.out.as_ptr().add(t.rows.out_base + 16 * h);
                for (i, row) in half.iter_mut().enumerate().take(t.rows.m) {
                    *row = load16_avx2(out.add(i * t.rows.out_step), t.rows.n - 16 * h);
                }
            }
            half
        }
    }

    /// Stores half `h`'s accumulators of the tile's rows (after ReLU if asked).
    #[inline(always)]
    unsafe fn finish_half<T: FloatElement>(t: &mut Tile<T>, h: usize, half: &Half) {
        // SAFETY: this function's contract, which its caller keeps: the CPU has the features it
        // uses (an `IsaToken` proved them) and its pointers stay inside the slices checked before.
        unsafe {
            let out = t.out.as_mut_ptr().add(t.rows.out_base + 16 * h);
            let zero = _mm256_setzero_ps();
            for (i, row) in half.iter().enumerate().take(t.rows.m) {
                let value = if t.relu {
                    row.map(|v| _mm256_max_ps(v, zero))
                } else {
                    *row
                };
                store16_avx2(out.add(i * t.rows.out_step), t.rows.n - 16 * h, value);
            }
        }
    }

    /// f16's pieces of the taps and the end of each block (`blocked`).
    type Blocks = (ArrayVec<[Tap; 128]>, ArrayVec<[usize; 64]>);

    /// Where a piece's values start in the rows `reduce256` reads.
    #[derive(Clone, Copy)]
    enum Placement {
        /// At the piece's own offset `a` (the input rows themselves).
        InPlace,
        /// Back to back from the start, in the order of the pieces (a widened block).
        Packed,
    }
    use Placement::{InPlace, Packed};

    /// `reduce256` on a widened block, compiled on its own: there its loop keeps all 12
    /// accumulators in registers, where inlined into the block loop it was once given a spilled
    /// accumulator (a third slower).
    #[inline(never)]
    #[target_feature(enable = "avx2,fma,f16c")]
    unsafe fn reduce256_outlined<T: FloatElement>(
        half: &mut Half,
        rows: &[*const f32; MR256],
        pieces: &[Tap],
        panel: *const T,
    ) {
        // SAFETY: as `reduce256`'s, which the caller keeps.
        unsafe { reduce256(half, rows, pieces, Packed, panel) }
    }

    /// `half[i] += Σ_pieces Σ_k rows[i][start + k] · panel[piece.b + k·NR ..][..16]`, each piece's
    /// `start` as `placement` says.
    #[inline(always)]
    unsafe fn reduce256<T: FloatElement>(
        half: &mut Half,
        rows: &[*const f32; MR256],
        pieces: &[Tap],
        placement: Placement,
        panel: *const T,
    ) {
        // SAFETY: this function's contract, which its caller keeps: the CPU has the features it
        // uses (an `IsaToken` proved them) and its pointers stay inside the slices checked before.
        unsafe {
            // A local copy, so that the accumulators live in registers through the loops.
            let mut acc = *half;
            let mut packed = 0;
            for piece in pieces {
                let mut b = panel.add(piece.b);
                let start = match placement {
                    InPlace => piece.a,
                    Packed => packed as isize,
                };
                packed += piece.k;
                let row: [*const f32; MR256] = rows.map(|r| r.offset(start));
                for k in 0..piece.k {
                    let bv = [T::load8(b), T::load8(b.add(8))];
                    b = b.add(NR);
                    for i in 0..MR256 {
                        let a = _mm256_broadcast_ss(&*row[i].add(k));
                        for v in 0..2 {
                            acc[i][v] = _mm256_fmadd_ps(a, bv[v], acc[i][v]);
                        }
                    }
                }
            }
            *half = acc;
        }
    }

    /// The first `n` (of 16) values at `p` as two vectors; missing lanes are zero.
    #[inline(always)]
    unsafe fn load16_avx2<T: FloatElement>(p: *const T, n: usize) -> [__m256; 2] {
        // SAFETY: this function's contract, which its caller keeps: the CPU has the features it
        // uses (an `IsaToken` proved them) and its pointers stay inside the slices checked before.
        unsafe {
            if n >= 16 {
                return [T::load8(p), T::load8(p.add(8))];
            }
            let mut tmp = [T::default(); 16];
            core::ptr::copy_nonoverlapping(p, tmp.as_mut_ptr(), n);
            [T::load8(tmp.as_ptr()), T::load8(tmp.as_ptr().add(8))]
        }
    }

    /// Stores the first `n` (of 16) lanes of `v` at `p`.
    #[inline(always)]
    unsafe fn store16_avx2<T: FloatElement>(p: *mut T, n: usize, v: [__m256; 2]) {
        // SAFETY: this function's contract, which its caller keeps: the CPU has the features it
        // uses (an `IsaToken` proved them) and its pointers stay inside the slices checked before.
        unsafe {
            if n >= 16 {
                T::store8(p, v[0]);
                T::store8(p.add(8), v[1]);
            } else {
                let mut tmp = [T::default(); 16];
                T::store8(tmp.as_mut_ptr(), v[0]);
                T::store8(tmp.as_mut_ptr().add(8), v[1]);
                core::ptr::copy_nonoverlapping(tmp.as_ptr(), p, n);
            }
        }
    }
}

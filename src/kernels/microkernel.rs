//! Register-tiled multiply-accumulate tiles, the inner loop of every convolution and matrix product.
//!
//! A tile computes `m ≤ MR` output pixels × `n ≤ NR` output channels:
//! `out[i][j] = (accumulate ? out[i][j] : bias[j]) + Σ_taps Σ_k input[a_base + tap.a + i·a_step + k] · panel[tap.b + k·NR + j]`,
//! optionally followed by ReLU. The scalar tile is the specification; the AVX2 and AVX-512 tiles compute
//! the same sums in the same order, with fused multiply-adds where the scalar tile rounds the product
//! first (so they agree to float rounding, not bit for bit).

use super::isa::Isa;

/// Output channels per packed weight panel (two AVX-512 registers).
pub const NR: usize = 32;

/// One contiguous run of the reduction: `k` input values starting `a` elements after the pixel's
/// origin, multiplied by `k` panel rows starting at panel element `b`.
#[derive(Clone, Copy, Debug, Default)]
pub struct Tap {
    pub a: isize,
    pub b: usize,
    pub k: usize,
}

pub struct Tile<'a> {
    pub input: &'a [f32],
    pub a_base: isize,
    pub a_step: usize,
    pub taps: &'a [Tap],
    pub panel: &'a [f32],
    pub bias: &'a [f32],
    pub out: &'a mut [f32],
    pub out_base: usize,
    pub out_step: usize,
    pub m: usize,
    pub n: usize,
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

impl Tile<'_> {
    /// Checks every index the tile will touch, so the SIMD tiles below may use unchecked pointers.
    fn check(&self, mr: usize) {
        assert!(
            self.m >= 1 && self.m <= mr && self.n >= 1 && self.n <= NR,
            "tile {}x{} exceeds {mr}x{NR}",
            self.m,
            self.n
        );
        assert!(self.bias.len() >= NR);
        for tap in self.taps {
            let first = self.a_base + tap.a;
            assert!(first >= 0, "tap reads before the input");
            let end = first as usize + (self.m - 1) * self.a_step + tap.k;
            assert!(end <= self.input.len(), "tap reads past the input");
            assert!(
                tap.b + tap.k * NR <= self.panel.len(),
                "tap reads past the weight panel"
            );
        }
        assert!(
            self.out_base + (self.m - 1) * self.out_step + self.n <= self.out.len(),
            "tile writes past the output"
        );
    }

    pub fn run(&mut self, isa: Isa) {
        self.check(rows_per_tile(isa));
        match isa {
            Isa::Scalar => self.run_scalar(),
            #[cfg(target_arch = "x86_64")]
            // SAFETY: the session only selects AVX2 or AVX-512 after detecting them, and `check` bounded
            // every pointer the tile dereferences.
            Isa::Avx2 => unsafe { x86::tile_avx2(self) },
            #[cfg(target_arch = "x86_64")]
            Isa::Avx512 | Isa::Vnni => unsafe { x86::tile_avx512(self) },
            #[cfg(not(target_arch = "x86_64"))]
            _ => self.run_scalar(),
        }
    }

    fn run_scalar(&mut self) {
        for i in 0..self.m {
            let o = self.out_base + i * self.out_step;
            let mut acc = [0f32; NR];
            if self.accumulate {
                acc[..self.n].copy_from_slice(&self.out[o..o + self.n]);
            } else {
                acc.copy_from_slice(&self.bias[..NR]);
            }
            for tap in self.taps {
                let a0 = (self.a_base + tap.a) as usize + i * self.a_step;
                let a = &self.input[a0..a0 + tap.k];
                let b = &self.panel[tap.b..tap.b + tap.k * NR];
                for (av, row) in a.iter().zip(b.chunks_exact(NR)) {
                    for (acc_j, b_j) in acc.iter_mut().zip(row) {
                        *acc_j += av * b_j;
                    }
                }
            }
            for (dst, v) in self.out[o..o + self.n].iter_mut().zip(acc) {
                *dst = if self.relu { v.max(0.0) } else { v };
            }
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use super::{Tile, NR};
    use std::arch::x86_64::*;

    /// Lane mask of the `n` valid channels among the 16 of vector `v`.
    fn lanes(n: usize, v: usize) -> __mmask16 {
        let valid = n.saturating_sub(16 * v).min(16);
        ((1u32 << valid) - 1) as __mmask16
    }

    #[target_feature(enable = "avx512f")]
    pub unsafe fn tile_avx512(t: &mut Tile) {
        const MR: usize = super::rows_per_tile(super::Isa::Avx512);
        const V: usize = NR / 16;
        let input = t.input.as_ptr();
        let out = t.out.as_mut_ptr();
        let masks: [__mmask16; V] = core::array::from_fn(|v| lanes(t.n, v));
        let bias: [__m512; V] =
            core::array::from_fn(|v| _mm512_loadu_ps(t.bias.as_ptr().add(16 * v)));
        let mut acc = [bias; MR];
        if t.accumulate {
            for (i, row) in acc.iter_mut().enumerate().take(t.m) {
                let o = out.add(t.out_base + i * t.out_step);
                for v in 0..V {
                    row[v] = _mm512_maskz_loadu_ps(masks[v], o.add(16 * v));
                }
            }
        }
        for tap in t.taps {
            let origin = input.offset(t.a_base + tap.a);
            // Rows past `m` repeat the last valid row: wasted work, but no out-of-bounds read.
            let rows: [*const f32; MR] =
                core::array::from_fn(|i| origin.add(i.min(t.m - 1) * t.a_step));
            let mut b = t.panel.as_ptr().add(tap.b);
            for k in 0..tap.k {
                let bv: [__m512; V] = core::array::from_fn(|v| _mm512_loadu_ps(b.add(16 * v)));
                b = b.add(NR);
                for i in 0..MR {
                    let a = _mm512_set1_ps(*rows[i].add(k));
                    for v in 0..V {
                        acc[i][v] = _mm512_fmadd_ps(a, bv[v], acc[i][v]);
                    }
                }
            }
        }
        let zero = _mm512_setzero_ps();
        for (i, row) in acc.iter().enumerate().take(t.m) {
            let o = out.add(t.out_base + i * t.out_step);
            for v in 0..V {
                let value = if t.relu {
                    _mm512_max_ps(row[v], zero)
                } else {
                    row[v]
                };
                _mm512_mask_storeu_ps(o.add(16 * v), masks[v], value);
            }
        }
    }

    #[target_feature(enable = "avx2,fma")]
    pub unsafe fn tile_avx2(t: &mut Tile) {
        const MR: usize = 6;
        let input = t.input.as_ptr();
        let panel = t.panel.as_ptr();
        let out = t.out.as_mut_ptr();
        // The 32-channel panel is done as two 16-channel halves so that 12 accumulators fit in 16 registers.
        for part in 0..NR / 16 {
            let col = part * 16;
            if col >= t.n {
                break;
            }
            let n_here = (t.n - col).min(16);
            let mut acc_a = [_mm256_loadu_ps(t.bias.as_ptr().add(col)); MR];
            let mut acc_b = [_mm256_loadu_ps(t.bias.as_ptr().add(col + 8)); MR];
            if t.accumulate {
                for i in 0..t.m {
                    let mut tmp = [0f32; 16];
                    core::ptr::copy_nonoverlapping(
                        out.add(t.out_base + i * t.out_step + col),
                        tmp.as_mut_ptr(),
                        n_here,
                    );
                    acc_a[i] = _mm256_loadu_ps(tmp.as_ptr());
                    acc_b[i] = _mm256_loadu_ps(tmp.as_ptr().add(8));
                }
            }
            for tap in t.taps {
                let origin = input.offset(t.a_base + tap.a);
                let rows: [*const f32; MR] =
                    core::array::from_fn(|i| origin.add(i.min(t.m - 1) * t.a_step));
                let mut b = panel.add(tap.b + col);
                for k in 0..tap.k {
                    let b_a = _mm256_loadu_ps(b);
                    let b_b = _mm256_loadu_ps(b.add(8));
                    b = b.add(NR);
                    for i in 0..MR {
                        let a = _mm256_broadcast_ss(&*rows[i].add(k));
                        acc_a[i] = _mm256_fmadd_ps(a, b_a, acc_a[i]);
                        acc_b[i] = _mm256_fmadd_ps(a, b_b, acc_b[i]);
                    }
                }
            }
            let zero = _mm256_setzero_ps();
            for i in 0..t.m {
                let (mut va, mut vb) = (acc_a[i], acc_b[i]);
                if t.relu {
                    va = _mm256_max_ps(va, zero);
                    vb = _mm256_max_ps(vb, zero);
                }
                let o = out.add(t.out_base + i * t.out_step + col);
                if n_here == 16 {
                    _mm256_storeu_ps(o, va);
                    _mm256_storeu_ps(o.add(8), vb);
                } else {
                    let mut tmp = [0f32; 16];
                    _mm256_storeu_ps(tmp.as_mut_ptr(), va);
                    _mm256_storeu_ps(tmp.as_mut_ptr().add(8), vb);
                    core::ptr::copy_nonoverlapping(tmp.as_ptr(), o, n_here);
                }
            }
        }
    }
}

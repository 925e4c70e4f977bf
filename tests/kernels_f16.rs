//! The f16 profile's kernels (f16 storage, f32 arithmetic): every ISA's register tile and dot product
//! against the scalar ones, and the scalar tile against an f64 reference on the decoded inputs. The tile
//! is driven directly, on random shapes with tails in every dimension.

use csflow::testing::kernels::dot;
use csflow::testing::kernels::IsaToken;
use csflow::testing::kernels::{rows_per_tile, Tap, Tile, TileRows, NR};
use half::f16;

/// A small deterministic generator (xorshift).
struct Rng(u64);
impl Rng {
    fn bits(&mut self) -> u64 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        self.0
    }
    fn below(&mut self, n: usize) -> usize {
        (self.bits() % n as u64) as usize
    }
    /// In [-1, 1), rounded to f16.
    fn half(&mut self) -> f16 {
        f16::from_f32((self.bits() >> 40) as f32 / (1u64 << 23) as f32 - 1.0)
    }
    fn halves(&mut self, n: usize) -> Vec<f16> {
        (0..n).map(|_| self.half()).collect()
    }
    /// `j / 1024` with |j| < 1024 (`int`: a small integer instead): with such inputs every product and
    /// every partial sum of the tiles below is exact in f32, whatever the order or fusing.
    fn exact(&mut self, int: bool) -> f16 {
        let v = if int {
            self.below(17) as f32 - 8.0
        } else {
            (self.below(2047) as f32 - 1023.0) / 1024.0
        };
        f16::from_f32(v)
    }
}

/// One random tile problem; `exact` draws inputs whose sums are exact in f32.
struct Case {
    input: Vec<f16>,
    panel: Vec<f16>,
    bias: Vec<f32>,
    out: Vec<f16>,
    taps: Vec<Tap>,
    a_base: isize,
    a_step: usize,
    out_step: usize,
    m: usize,
    n: usize,
    accumulate: bool,
    relu: bool,
}

impl Case {
    fn random(rng: &mut Rng, mr: usize, exact: bool) -> Case {
        let m = 1 + rng.below(mr);
        let n = 1 + rng.below(NR);
        // Reduction lengths around the vector widths and the 128-value widening chunk, up to 2000.
        let ks = [
            1, 2, 7, 8, 9, 15, 16, 17, 31, 127, 128, 129, 300, 1000, 2000,
        ];
        let taps_n = 1 + rng.below(3);
        let (mut taps, mut b) = (Vec::new(), 0);
        for _ in 0..taps_n {
            let k = if rng.below(2) == 0 {
                ks[rng.below(ks.len())]
            } else {
                1 + rng.below(400)
            };
            let a = rng.below(50) as isize - 20;
            taps.push(Tap { a, b, k });
            b += k * NR + rng.below(3) * NR;
        }
        let a_base = 20 + rng.below(5) as isize;
        let a_step = 1 + rng.below(70);
        // The input ends exactly where the last row of the furthest tap does: no slack to read into.
        let len = taps
            .iter()
            .map(|t| (a_base + t.a) as usize + (m - 1) * a_step + t.k)
            .max()
            .unwrap();
        let out_step = n + rng.below(40);
        let out_len = (m - 1) * out_step + n + rng.below(3);
        let mut draw = |n: usize, scale_int: bool| -> Vec<f16> {
            (0..n)
                .map(|_| {
                    if exact {
                        rng.exact(scale_int)
                    } else {
                        rng.half()
                    }
                })
                .collect()
        };
        let input = draw(len, true);
        let panel = draw(b, false);
        let bias = draw(NR, false).iter().map(|v| v.to_f32()).collect();
        let out = draw(out_len, false);
        Case {
            input,
            panel,
            bias,
            out,
            taps,
            a_base,
            a_step,
            out_step,
            m,
            n,
            accumulate: rng.below(2) == 0,
            relu: rng.below(2) == 0,
        }
    }

    /// Runs rows `first..first + m` as one tile on `out`.
    fn tile(&self, isa: IsaToken, out: &mut [f16], first: usize, m: usize) {
        Tile {
            input: &self.input,
            taps: &self.taps,
            panel: &self.panel,
            bias: &self.bias,
            out,
            rows: TileRows {
                a_base: self.a_base + (first * self.a_step) as isize,
                a_step: self.a_step,
                out_base: first * self.out_step,
                out_step: self.out_step,
                m,
                n: self.n,
            },
            accumulate: self.accumulate,
            relu: self.relu,
        }
        .run(isa);
    }

    fn run(&self, isa: IsaToken) -> Vec<f16> {
        let mut out = self.out.clone();
        self.tile(isa, &mut out, 0, self.m);
        out
    }

    /// The scalar tile, one row at a time (its own tile height is smaller than the SIMD ones').
    fn run_scalar(&self) -> Vec<f16> {
        let mut out = self.out.clone();
        for i in 0..self.m {
            self.tile(IsaToken::SCALAR, &mut out, i, 1);
        }
        out
    }

    /// Output `(i, j)` in f64 from the decoded inputs (before ReLU), and `Σ|terms|`, the scale of the
    /// f32 summation error.
    fn reference(&self, i: usize, j: usize) -> (f64, f64) {
        let o = i * self.out_step + j;
        let init = if self.accumulate {
            self.out[o].to_f64()
        } else {
            self.bias[j] as f64
        };
        let (mut sum, mut abs) = (init, init.abs());
        for t in &self.taps {
            let a0 = (self.a_base + t.a) as usize + i * self.a_step;
            for k in 0..t.k {
                let p = self.input[a0 + k].to_f64() * self.panel[t.b + k * NR + j].to_f64();
                sum += p;
                abs += p.abs();
            }
        }
        (sum, abs)
    }

    fn is_written(&self, index: usize) -> bool {
        index / self.out_step < self.m && index % self.out_step < self.n
    }
}

/// The spacing of f16 values around `v` (normal range; subnormals are 2^-24 apart).
fn f16_ulp(v: f64) -> f64 {
    let v = v.abs().max(f64::MIN_POSITIVE);
    2f64.powi((v.log2().floor() as i32 - 10).max(-24))
}

fn check_untouched(case: &Case, got: &[f16], what: &str) {
    for (index, (g, before)) in got.iter().zip(&case.out).enumerate() {
        if !case.is_written(index) {
            assert_eq!(
                g.to_bits(),
                before.to_bits(),
                "{what}: element {index} outside the tile was written"
            );
        }
    }
}

#[test]
fn f16_tiles_match_the_scalar_tile_on_every_isa() {
    let mut rng = Rng(0x9e3779b97f4a7c15);
    for isa in IsaToken::available() {
        for c in 0..80 {
            let case = Case::random(&mut rng, rows_per_tile(isa.isa()), false);
            let (got, want) = (case.run(isa), case.run_scalar());
            check_untouched(&case, &got, &format!("{isa}"));
            for i in 0..case.m {
                for j in 0..case.n {
                    let o = i * case.out_step + j;
                    let (g, w) = (got[o].to_f64(), want[o].to_f64());
                    // Both round an f32 sum to f16: one f16 ulp apart at most, plus the f32 difference
                    // (FMA versus rounded products: at most 2^-24·Σ|terms|, allowed 16 times that).
                    let tolerance = f16_ulp(g.abs().max(w.abs())) + 1e-6 * case.reference(i, j).1;
                    assert!(
                        (g - w).abs() <= tolerance,
                        "{isa} case {c} ({}x{}, taps {:?}, accumulate {}, relu {}) [{i}][{j}]: {g} vs {w}",
                        case.m, case.n, case.taps, case.accumulate, case.relu
                    );
                }
            }
        }
    }
}

/// With inputs whose f32 sums are exact, every ISA must produce the very bits of the scalar tile, which
/// encodes with `half::f16::from_f32`: this pins the SIMD stores to round to nearest, ties to even.
#[test]
fn f16_tiles_round_exact_sums_like_the_scalar_tile() {
    let mut rng = Rng(0x2545f4914f6cdd1d);
    let mut ties = 0;
    for isa in IsaToken::available() {
        for c in 0..60 {
            let case = Case::random(&mut rng, rows_per_tile(isa.isa()), true);
            let (got, want) = (case.run(isa), case.run_scalar());
            for i in 0..case.m {
                for j in 0..case.n {
                    let o = i * case.out_step + j;
                    let (exact, _) = case.reference(i, j);
                    let exact = if case.relu { exact.max(0.0) } else { exact };
                    let rounded = f16::from_f64(exact);
                    ties += ((rounded.to_f64() - exact).abs() == f16_ulp(exact) / 2.0) as usize;
                    assert_eq!(
                        want[o].to_bits(),
                        rounded.to_bits(),
                        "scalar case {c} [{i}][{j}]"
                    );
                    assert_eq!(
                        got[o].to_bits(),
                        want[o].to_bits(),
                        "{isa} case {c} [{i}][{j}]"
                    );
                }
            }
        }
    }
    assert!(ties > 0, "no rounding tie was exercised");
}

#[test]
fn f16_scalar_tile_matches_an_f64_reference() {
    let mut rng = Rng(7);
    for c in 0..150 {
        let case = Case::random(&mut rng, 8, false);
        let got = case.run_scalar();
        check_untouched(&case, &got, "scalar");
        for i in 0..case.m {
            for j in 0..case.n {
                let (want, scale) = case.reference(i, j);
                let want = if case.relu { want.max(0.0) } else { want };
                let g = got[i * case.out_step + j].to_f64();
                // Half an f16 ulp for the final rounding (one, as f32 error can cross a rounding
                // boundary) plus the f32 summation error, allowed 1e-6·Σ|terms|.
                let tolerance = f16_ulp(want) + 1e-6 * scale;
                assert!(
                    (g - want).abs() <= tolerance,
                    "case {c} ({}x{}, taps {:?}, accumulate {}) [{i}][{j}]: {g} vs {want}",
                    case.m,
                    case.n,
                    case.taps,
                    case.accumulate
                );
            }
        }
    }
}

#[test]
fn f16_dot_products_match_on_every_isa() {
    let mut rng = Rng(11);
    for n in 0..=300 {
        let (a, b) = (rng.halves(n), rng.halves(n));
        let exact: f64 = a.iter().zip(&b).map(|(x, y)| x.to_f64() * y.to_f64()).sum();
        let scale: f64 = a
            .iter()
            .zip(&b)
            .map(|(x, y)| (x.to_f64() * y.to_f64()).abs())
            .sum();
        // Small integers: every partial sum is exact, so every ISA must return the exact value.
        let ints: Vec<f16> = (0..2 * n).map(|_| rng.exact(true)).collect();
        let (ia, ib) = ints.split_at(n);
        let int_exact: f64 = ia
            .iter()
            .zip(ib)
            .map(|(x, y)| x.to_f64() * y.to_f64())
            .sum();
        for isa in IsaToken::available() {
            let got = dot(isa, &a, &b) as f64;
            assert!(
                (got - exact).abs() <= 1e-6 * scale + 1e-30,
                "{isa} n={n}: {got} vs {exact}"
            );
            assert_eq!(dot(isa, ia, ib) as f64, int_exact, "{isa} n={n}, integers");
        }
    }
}

/// The profile's own half conversions (integer arithmetic, used by the element-wise ops) against the
/// `half` crate: every half value decodes alike, and encoding rounds alike on a dense sweep of floats
/// (ties, subnormals, overflow, infinities, NaN).
#[test]
fn element_conversions_match_the_half_crate() {
    use csflow::testing::kernels::{Element, Quant};
    let q = Quant::IDENTITY;
    for bits in 0..=u16::MAX {
        let h = f16::from_bits(bits);
        let (ours, theirs) = (h.decode(q), h.to_f32());
        assert!(
            ours.to_bits() == theirs.to_bits() || (ours.is_nan() && theirs.is_nan()),
            "decode {bits:#06x}: {ours} vs {theirs}"
        );
    }
    let mut x: u32 = 0;
    while x < u32::MAX - 4093 {
        let v = f32::from_bits(x);
        let (ours, theirs) = (<f16 as Element>::encode(v, q), f16::from_f32(v));
        assert!(
            ours.to_bits() == theirs.to_bits() || (ours.is_nan() && theirs.is_nan()),
            "encode {v:e} ({x:#010x}): {:#06x} vs {:#06x}",
            ours.to_bits(),
            theirs.to_bits()
        );
        x += 4093;
    }
}

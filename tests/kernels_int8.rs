//! The int8 kernels: every ISA path bit for bit against the scalar tile, the scalar tile against a naive
//! i64/i128 loop, weight packing against the index formulas, and the fixed-point helpers' edge cases.

use csflow::testing::kernels::{
    dot_u8, pack_int8_into, q_rows_per_tile, quantize_multiplier, requantize, zero_sums_into,
    QTile, Requant, Tap, TileRows, NR,
};
use csflow::testing::kernels::{ConvShape, IsaToken};

/// A small deterministic generator (xorshift).
struct Rng(u64);
impl Rng {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        self.0
    }
    fn below(&mut self, n: usize) -> usize {
        (self.next() % n as u64) as usize
    }
    fn range(&mut self, lo: i64, hi: i64) -> i64 {
        lo + (self.next() % (hi - lo + 1) as u64) as i64
    }
    /// Bytes with the extremes (0/255, −128/127) over-represented.
    fn u8s(&mut self, n: usize) -> Vec<u8> {
        (0..n)
            .map(|_| match self.below(8) {
                0 => 0,
                1 => 255,
                _ => self.next() as u8,
            })
            .collect()
    }
    fn i8s(&mut self, n: usize) -> Vec<i8> {
        (0..n)
            .map(|_| match self.below(8) {
                0 => -128,
                1 => 127,
                _ => self.next() as i8,
            })
            .collect()
    }
    /// log-uniform in [lo, hi].
    fn log_uniform(&mut self, lo: f64, hi: f64) -> f64 {
        let u = (self.next() >> 11) as f64 / (1u64 << 53) as f64;
        (lo.ln() + u * (hi.ln() - lo.ln())).exp()
    }
}

/// One random tile problem; rows are `a_step` apart in `input`, outputs `out_step` apart.
struct Case {
    input: Vec<u8>,
    a_base: isize,
    a_step: usize,
    taps: Vec<Tap>,
    panel: Vec<i8>,
    bias: Vec<i32>,
    requant: Requant,
    out_step: usize,
    m: usize,
    n: usize,
}

const OUT_BASE: usize = 3;
const SENTINEL: u8 = 0xa5;

fn random_requant(rng: &mut Rng, wild: bool) -> Requant {
    let mut rq = Requant {
        multiplier: [0; NR],
        shift: [0; NR],
        zero: [0; NR],
        relu: rng.below(2) == 1,
    };
    for j in 0..NR {
        (rq.multiplier[j], rq.shift[j]) = if wild {
            // Any multiplier and shift the output stage accepts, to exercise its 64-bit range.
            (rng.next() as i32, rng.range(1, 62) as i32)
        } else {
            quantize_multiplier(rng.log_uniform(1e-6, 8.0))
        };
        rq.zero[j] = match rng.below(4) {
            0 => 0,
            1 => 255,
            _ => rng.range(0, 255) as i32,
        };
    }
    rq
}

fn random_case(rng: &mut Rng, m: usize, n: usize) -> Case {
    let a_step = rng.range(1, 3000) as usize;
    let taps_n = rng.range(1, 4) as usize;
    let mut taps = Vec::new();
    let mut panel_len = 0;
    let mut reach = 0isize;
    for _ in 0..taps_n {
        // Mostly short reductions, sometimes up to 2304 (a 3×3 conv over 256 channels).
        let k = 4 * if rng.below(4) == 0 {
            rng.range(1, 576)
        } else {
            rng.range(1, 40)
        } as usize;
        let a = rng.range(-50, 200) as isize;
        let b = 4 * NR * rng.range(0, 10) as usize;
        panel_len = panel_len.max(b + k * NR);
        reach = reach.max(a + k as isize);
        taps.push(Tap { a, b, k });
    }
    let a_base = 50 + rng.range(0, 7) as isize;
    let input_len = (a_base + reach) as usize + (m - 1) * a_step + rng.below(5);
    let wild = rng.below(4) == 0;
    let bias = (0..NR)
        .map(|_| {
            if wild {
                // Near the i32 limits the sums wrap, which every path must do alike (no saturation).
                match rng.below(3) {
                    0 => i32::MAX - rng.below(1 << 16) as i32,
                    1 => i32::MIN + rng.below(1 << 16) as i32,
                    _ => rng.next() as i32,
                }
            } else {
                rng.range(-1 << 20, 1 << 20) as i32
            }
        })
        .collect();
    Case {
        input: rng.u8s(input_len),
        a_base,
        a_step,
        taps,
        panel: rng.i8s(panel_len),
        bias,
        requant: random_requant(rng, wild),
        out_step: n + rng.below(4),
        m,
        n,
    }
}

/// The case's outputs computed by `isa` as one tile of all `m` rows (it runs them as register tiles of
/// `q_rows_per_tile(isa.isa())` rows itself).
fn run(isa: IsaToken, c: &Case) -> Vec<u8> {
    let mut out = vec![SENTINEL; OUT_BASE + (c.m - 1) * c.out_step + c.n + 5];
    QTile {
        input: &c.input,
        taps: &c.taps,
        panel: &c.panel,
        bias: &c.bias,
        requant: &c.requant,
        out: &mut out,
        rows: TileRows {
            a_base: c.a_base,
            a_step: c.a_step,
            out_base: OUT_BASE,
            out_step: c.out_step,
            m: c.m,
            n: c.n,
        },
    }
    .run(isa);
    out
}

/// The spec written out directly: i64 sums, i128 rounding by floor division, zero point, clamp.
fn naive(c: &Case) -> Vec<u8> {
    let mut out = vec![SENTINEL; OUT_BASE + (c.m - 1) * c.out_step + c.n + 5];
    for i in 0..c.m {
        for j in 0..c.n {
            let mut acc = c.bias[j] as i64;
            for tap in &c.taps {
                for k in 0..tap.k {
                    let x = c.input[(c.a_base + tap.a) as usize + i * c.a_step + k] as i64;
                    let w = c.panel[tap.b + (k / 4) * 4 * NR + 4 * j + k % 4] as i64;
                    acc += x * w;
                }
            }
            let rq = &c.requant;
            let scaled = (acc as i128 * rq.multiplier[j] as i128).div_euclid(1i128 << rq.shift[j])
                + if (acc as i128 * rq.multiplier[j] as i128).rem_euclid(1i128 << rq.shift[j])
                    >= 1i128 << (rq.shift[j] - 1)
                {
                    1
                } else {
                    0
                };
            let lo = if rq.relu { rq.zero[j] } else { 0 } as i128;
            out[OUT_BASE + i * c.out_step + j] = (rq.zero[j] as i128 + scaled).clamp(lo, 255) as u8;
        }
    }
    out
}

#[test]
fn every_isa_matches_the_scalar_tile_bit_for_bit() {
    let mut rng = Rng(0x9e3779b97f4a7c15);
    let isas: Vec<IsaToken> = IsaToken::available().collect();
    println!("ISAs: {isas:?}");
    for isa in isas.into_iter().filter(|&isa| isa != IsaToken::SCALAR) {
        for case in 0..300 {
            // Register tiles and runs of several, with a short last one.
            let m = 1 + case % (3 * q_rows_per_tile(isa.isa()) + 1);
            let n = [1, 5, 17, 31, 32][rng.below(5)];
            let c = random_case(&mut rng, m, n);
            let want = run(IsaToken::SCALAR, &c);
            let got = run(isa, &c);
            assert!(
                got == want,
                "{isa} case {case} (m {m}, n {n}, taps {:?}): first difference at {:?}",
                c.taps,
                got.iter().zip(&want).position(|(a, b)| a != b)
            );
        }
    }
}

#[test]
fn scalar_tile_matches_naive_loops() {
    let mut rng = Rng(17);
    let mut inside_the_range = 0;
    for case in 0..200 {
        let m = 1 + rng.below(20);
        let n = [1, 5, 17, 31, 32][rng.below(5)];
        let mut c = random_case(&mut rng, m, n);
        // Keep the i32 accumulator from wrapping, which the naive i64 sum does not model.
        c.bias.iter_mut().for_each(|b| *b >>= 8);
        let got = run(IsaToken::SCALAR, &c);
        let want = naive(&c);
        assert!(
            got == want,
            "case {case}: first difference at {:?}",
            got.iter().zip(&want).position(|(a, b)| a != b)
        );
        if got.iter().any(|&v| v != 0 && v != 255 && v != SENTINEL) {
            inside_the_range += 1;
        }
    }
    // Values other than the clamp bounds must come out of most cases, or the test would prove little.
    assert!(inside_the_range > 100, "{inside_the_range} of 200 cases");
}

#[test]
fn outputs_are_spread_across_the_code_range() {
    // Sanity check of the random cases: realistic requantization produces many distinct codes.
    let mut rng = Rng(99);
    let mut seen = [false; 256];
    for _ in 0..100 {
        let c = random_case(&mut rng, 4, 32);
        run(IsaToken::SCALAR, &c)
            .iter()
            .for_each(|&v| seen[v as usize] = true);
    }
    assert!(seen.iter().filter(|&&s| s).count() > 200);
}

#[test]
fn packing_and_zero_sums_follow_the_index_formulas() {
    let mut rng = Rng(5);
    // (cout, cin, kh, kw)
    for (cout, cin, kh, kw) in [
        (1, 4, 1, 1),
        (33, 8, 3, 3),
        (64, 12, 1, 5),
        (70, 4, 7, 7),
        (5, 256, 3, 3),
    ] {
        let shape = ConvShape::new(cout, cin, kh, kw, 1, 0, 0);
        let taps = kh * kw;
        let weight = rng.i8s(cout * cin * taps);
        let panels_n = cout.div_ceil(NR);
        let mut panels = vec![99i8; panels_n * taps * cin * NR + 7];
        pack_int8_into(&shape, &weight, &mut panels);
        let mut want = vec![0i8; panels_n * taps * cin * NR];
        for o in 0..cout {
            for i in 0..cin {
                for t in 0..taps {
                    let (p, j, k) = (o / NR, o % NR, t * cin + i);
                    want[p * taps * cin * NR + (k / 4) * 4 * NR + 4 * j + k % 4] =
                        weight[(o * cin + i) * taps + t];
                }
            }
        }
        assert_eq!(&panels[..want.len()], &want[..], "{shape:?}");
        assert!(
            panels[want.len()..].iter().all(|&v| v == 99),
            "wrote past the panels"
        );

        let zeros: Vec<i32> = (0..cin).map(|_| rng.range(0, 255) as i32).collect();
        let mut sums = vec![-1i32; panels_n * taps * NR];
        zero_sums_into(&shape, &weight, &zeros, &mut sums);
        for p in 0..panels_n {
            for t in 0..taps {
                for j in 0..NR {
                    let o = p * NR + j;
                    let want: i32 = if o < cout {
                        (0..cin)
                            .map(|i| zeros[i] * weight[(o * cin + i) * taps + t] as i32)
                            .sum()
                    } else {
                        0
                    };
                    assert_eq!(
                        sums[(p * taps + t) * NR + j],
                        want,
                        "{shape:?} p {p} t {t} j {j}"
                    );
                }
            }
        }
    }
}

#[test]
fn packed_weights_drive_the_tile_like_a_convolution_tap() {
    // A 1×2 kernel over a 1×2 input, as conv.rs lays it out: tap.b = (t·cin + i)·NR, one merged run.
    let mut rng = Rng(23);
    let (cout, cin) = (40, 8);
    let shape = ConvShape::new(cout, cin, 1, 2, 1, 0, 0);
    let weight = rng.i8s(cout * cin * 2);
    let mut panels = vec![0i8; 2 * 2 * cin * NR];
    pack_int8_into(&shape, &weight, &mut panels);
    let input = rng.u8s(2 * cin);
    let rq = Requant {
        multiplier: [1 << 30; NR],
        shift: [38; NR], // 2^-8
        zero: [128; NR],
        relu: false,
    };
    for isa in IsaToken::available() {
        for p in 0..2 {
            let mut out = [0u8; NR];
            let n = (cout - p * NR).min(NR);
            QTile {
                input: &input,
                taps: &[Tap {
                    a: 0,
                    b: 0,
                    k: 2 * cin,
                }],
                panel: &panels[p * 2 * cin * NR..],
                bias: &[0; NR],
                requant: &rq,
                out: &mut out,
                rows: TileRows {
                    a_base: 0,
                    a_step: 0,
                    out_base: 0,
                    out_step: 0,
                    m: 1,
                    n,
                },
            }
            .run(isa);
            // `j` is a tile column: it picks the output channel and the output slot.
            #[allow(clippy::needless_range_loop)]
            for j in 0..n {
                let o = p * NR + j;
                let acc: i32 = (0..cin)
                    .flat_map(|i| (0..2).map(move |t| (i, t)))
                    .map(|(i, t)| input[t * cin + i] as i32 * weight[(o * cin + i) * 2 + t] as i32)
                    .sum();
                assert_eq!(
                    out[j] as i32,
                    (128 + requantize(acc, 1 << 30, 38)).clamp(0, 255)
                );
            }
        }
    }
}

#[test]
fn quantize_multiplier_round_trips() {
    let mut rng = Rng(3);
    for _ in 0..10_000 {
        let real = rng.log_uniform(2.5e-10, 1e9);
        let (m, s) = quantize_multiplier(real);
        assert!(
            (1 << 30..=i32::MAX).contains(&m) && (1..=62).contains(&s),
            "{real}: {m} {s}"
        );
        let back = m as f64 * 2f64.powi(-s);
        assert!(
            ((back - real) / real).abs() < 2f64.powi(-29),
            "{real}: {back}"
        );
    }
    assert_eq!(quantize_multiplier(0.0), (0, 31));
    assert_eq!(quantize_multiplier(1.0), (1 << 30, 30));
    assert_eq!(quantize_multiplier(0.5), (1 << 30, 31));
    assert_eq!(quantize_multiplier(0.75), (3 << 29, 31));
    // Rounds up to 2^31, which becomes 2^30 with one shift less.
    assert_eq!(quantize_multiplier(1.0 - 2f64.powi(-33)), (1 << 30, 30));
    assert_eq!(quantize_multiplier(2f64.powi(-32)), (1 << 30, 62));
    assert_eq!(quantize_multiplier(2f64.powi(29) * 1.5), (3 << 29, 1));
}

#[test]
#[should_panic]
fn quantize_multiplier_rejects_negative() {
    quantize_multiplier(-0.5);
}

#[test]
#[should_panic]
fn quantize_multiplier_rejects_nan() {
    quantize_multiplier(f64::NAN);
}

#[test]
#[should_panic]
fn quantize_multiplier_rejects_infinity() {
    quantize_multiplier(f64::INFINITY);
}

#[test]
#[should_panic]
fn quantize_multiplier_rejects_too_large() {
    quantize_multiplier(2f64.powi(30));
}

#[test]
#[should_panic]
fn quantize_multiplier_rejects_too_small() {
    quantize_multiplier(1e-12);
}

#[test]
fn requantize_rounds_half_up() {
    let half = 1 << 30; // multiplier 2^30 with shift 31 is × 0.5
    assert_eq!(requantize(1, half, 31), 1); // 0.5 → 1
    assert_eq!(requantize(-1, half, 31), 0); // −0.5 → 0
    assert_eq!(requantize(3, half, 31), 2); // 1.5 → 2
    assert_eq!(requantize(-3, half, 31), -1); // −1.5 → −1
    assert_eq!(requantize(-2, half, 31), -1);
    assert_eq!(requantize(5, half, 32), 1); // 1.25 → 1
    assert_eq!(requantize(-5, half, 32), -1); // −1.25 → −1
    assert_eq!(requantize(7, half, 32), 2); // 1.75 → 2
    assert_eq!(requantize(-6, half, 32), -1); // −1.5 → −1
    assert_eq!(requantize(i32::MAX, i32::MAX, 1), i32::MAX); // saturates
    assert_eq!(requantize(i32::MIN, i32::MAX, 1), i32::MIN);
    assert_eq!(requantize(i32::MIN, i32::MIN, 62), 1); // 2^62 / 2^62
}

#[test]
fn simd_requantization_is_exact_at_halves_and_extremes() {
    // Accumulators landing exactly on .5 after scaling, and the i32 extremes, through every path.
    let mut rq = Requant {
        multiplier: [1 << 30; NR],
        shift: [0; NR],
        zero: [0; NR],
        relu: false,
    };
    for j in 0..NR {
        rq.shift[j] = 31 + (j % 4) as i32;
        rq.zero[j] = [0, 1, 128, 255][j / 8];
    }
    let accs = [
        -3,
        -1,
        0,
        1,
        3,
        5,
        -5,
        255,
        256,
        511,
        -511,
        i32::MAX,
        i32::MIN,
        1000,
    ];
    for &acc in &accs {
        for relu in [false, true] {
            rq.relu = relu;
            let want: Vec<u8> = (0..NR)
                .map(|j| {
                    let lo = if relu { rq.zero[j] } else { 0 };
                    (rq.zero[j] as i64 + requantize(acc, rq.multiplier[j], rq.shift[j]) as i64)
                        .clamp(lo as i64, 255) as u8
                })
                .collect();
            for isa in IsaToken::available() {
                let mut out = [0u8; NR];
                QTile {
                    input: &[],
                    taps: &[],
                    panel: &[],
                    bias: &[acc; NR],
                    requant: &rq,
                    out: &mut out,
                    rows: TileRows {
                        a_base: 0,
                        a_step: 0,
                        out_base: 0,
                        out_step: 0,
                        m: 1,
                        n: NR,
                    },
                }
                .run(isa);
                assert_eq!(&out[..], &want[..], "{isa} acc {acc} relu {relu}");
            }
        }
    }
}

#[test]
#[should_panic(expected = "tap reads past the input")]
fn tile_rejects_reads_past_the_input() {
    let rq = Requant {
        multiplier: [1 << 30; NR],
        shift: [31; NR],
        zero: [0; NR],
        relu: false,
    };
    let panel = vec![0i8; 8 * NR];
    let mut out = [0u8; NR];
    QTile {
        input: &[0u8; 11],
        taps: &[Tap { a: 0, b: 0, k: 8 }],
        panel: &panel,
        bias: &[0; NR],
        requant: &rq,
        out: &mut out,
        rows: TileRows {
            a_base: 0,
            a_step: 4,
            out_base: 0,
            out_step: 0,
            m: 2,
            n: NR,
        },
    }
    .run(IsaToken::detected());
}

#[test]
#[should_panic(expected = "whole groups")]
fn tile_rejects_partial_groups() {
    let rq = Requant {
        multiplier: [1 << 30; NR],
        shift: [31; NR],
        zero: [0; NR],
        relu: false,
    };
    let panel = vec![0i8; 8 * NR];
    let mut out = [0u8; NR];
    QTile {
        input: &[0u8; 64],
        taps: &[Tap { a: 0, b: 0, k: 6 }],
        panel: &panel,
        bias: &[0; NR],
        requant: &rq,
        out: &mut out,
        rows: TileRows {
            a_base: 0,
            a_step: 4,
            out_base: 0,
            out_step: 0,
            m: 1,
            n: NR,
        },
    }
    .run(IsaToken::SCALAR);
}

#[test]
fn dot_u8_matches_on_every_isa() {
    let mut rng = Rng(11);
    for n in 0..=300 {
        let (a, b) = (rng.u8s(n), rng.u8s(n));
        let (za, zb) = (rng.range(0, 255) as i32, rng.range(0, 255) as i32);
        let want: i64 = a
            .iter()
            .zip(&b)
            .map(|(&x, &y)| (x as i64 - za as i64) * (y as i64 - zb as i64))
            .sum();
        for isa in IsaToken::available() {
            assert_eq!(dot_u8(isa, &a, za, &b, zb) as i64, want, "{isa} n={n}");
        }
    }
    // All-extreme vectors: the largest per-lane products.
    let (a, b) = (vec![255u8; 257], vec![255u8; 257]);
    for isa in IsaToken::available() {
        assert_eq!(dot_u8(isa, &a, 0, &b, 0), 255 * 255 * 257, "{isa}");
        assert_eq!(dot_u8(isa, &a, 255, &b, 0), 0, "{isa}");
    }
}

#[test]
fn rows_past_m_are_never_read() {
    // With rows 2^40 bytes apart, reading any row past `m` would fault; a one-row tile must not.
    let rq = Requant {
        multiplier: [1 << 30; NR],
        shift: [34; NR], // × 1/16
        zero: [0; NR],
        relu: false,
    };
    let input = [200u8; 8];
    let panel = vec![1i8; 8 * NR];
    for isa in IsaToken::available() {
        let mut out = [0u8; NR];
        QTile {
            input: &input,
            taps: &[Tap { a: 0, b: 0, k: 8 }],
            panel: &panel,
            bias: &[0; NR],
            requant: &rq,
            out: &mut out,
            rows: TileRows {
                a_base: 0,
                a_step: 1 << 40,
                out_base: 0,
                out_step: 1 << 40,
                m: 1,
                n: NR,
            },
        }
        .run(isa);
        assert_eq!(out, [100; NR], "{isa}"); // 8 · 200 / 16
    }
}

//! f16 convolutions on the network's shapes: accuracy against f32 on the same (f16-representable) data,
//! and an ignored f32-versus-f16 throughput benchmark,
//! `cargo test --release --test f16_speed -- --ignored --nocapture`.

use csflow::testing::kernels::{conv2d, ConvShape, IsaToken, Layout, PackedConv};
use half::f16;

/// Deterministic values in [-1, 1), already f16-representable so both precisions see the same reals.
fn values(n: usize, seed: u64) -> Vec<f32> {
    let mut s = seed | 1;
    (0..n)
        .map(|_| {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            f16::from_f32((s >> 40) as f32 / (1u64 << 23) as f32 - 1.0).to_f32()
        })
        .collect()
}

struct Problem {
    shape: ConvShape,
    h: usize,
    w: usize,
    input: Vec<f32>,
    weight: Vec<f32>,
    bias: Vec<f32>,
}

impl Problem {
    fn new(shape: ConvShape, h: usize, w: usize, seed: u64) -> Problem {
        let scale = 1.0 / ((shape.cin * shape.taps()) as f32).sqrt();
        let weight = values(shape.cout * shape.cin * shape.taps(), seed * 3)
            .into_iter()
            .map(|v| f16::from_f32(v * scale).to_f32())
            .collect();
        Problem {
            shape,
            h,
            w,
            input: values(h * w * shape.cin, seed * 5),
            weight,
            bias: values(shape.cout, seed * 7),
        }
    }

    fn layouts(&self) -> (Layout, Layout) {
        let (oh, ow) = self.shape.output_size(self.h, self.w);
        (
            Layout::dense(self.h, self.w, self.shape.cin),
            Layout::dense(oh, ow, self.shape.cout),
        )
    }

    fn run_f32(&self, isa: IsaToken, conv: &PackedConv<f32>, relu: bool) -> Vec<f32> {
        let (il, ol) = self.layouts();
        let mut out = vec![0f32; ol.span()];
        conv2d(isa, conv.weights(), &self.input, il, &mut out, ol, relu);
        out
    }

    fn run_f16(
        &self,
        isa: IsaToken,
        conv: &PackedConv<f16>,
        input: &[f16],
        relu: bool,
    ) -> Vec<f16> {
        let (il, ol) = self.layouts();
        let mut out = vec![f16::ZERO; ol.span()];
        conv2d(isa, conv.weights(), input, il, &mut out, ol, relu);
        out
    }
}

/// The f16 convolution is the f32 one rounded once: within one f16 ulp plus f32 summation noise.
#[test]
fn f16_convolutions_round_the_f32_result_once() {
    let shapes = [
        (ConvShape::new(64, 64, 3, 3, 1, 1, 1), 5, 150),
        (ConvShape::new(40, 256, 3, 3, 1, 1, 1), 4, 37),
        (ConvShape::new(96, 384, 1, 5, 1, 0, 2), 3, 70),
        (ConvShape::new(64, 384, 5, 1, 1, 2, 0), 6, 20),
        (ConvShape::new(33, 648, 1, 1, 1, 0, 0), 2, 200),
        (ConvShape::new(64, 3, 7, 7, 2, 3, 3), 9, 90),
        (ConvShape::new(32, 200, 3, 3, 2, 1, 1), 5, 41),
    ];
    for (c, &(shape, h, w)) in shapes.iter().enumerate() {
        let p = Problem::new(shape, h, w, 11 + c as u64);
        let c32 = PackedConv::<f32>::pack(shape, &p.weight, Some(&p.bias));
        let c16 = PackedConv::<f16>::pack(shape, &p.weight, Some(&p.bias));
        let input16: Vec<f16> = p.input.iter().map(|&v| f16::from_f32(v)).collect();
        for isa in IsaToken::available() {
            let relu = c % 2 == 0;
            let want = p.run_f32(isa, &c32, relu);
            let got = p.run_f16(isa, &c16, &input16, relu);
            for (i, (g, w)) in got.iter().zip(&want).enumerate() {
                let (g, w) = (g.to_f32(), *w);
                let ulp = f16::from_f32(w).to_f32().abs().max(6.1e-5) / 1024.0;
                assert!(
                    (g - w).abs() <= ulp + 1e-4,
                    "{isa} {shape:?} element {i}: f16 {g} vs f32 {w}"
                );
            }
        }
    }
}

/// GMAC/s of f32 and f16 `conv2d` on the network's main shapes (widths and channels; a band of rows),
/// one thread, same run; the best of many alternating repetitions (the machine may be shared).
#[test]
#[ignore]
fn conv_throughput() {
    let isa = IsaToken::detected();
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .unwrap();
    let shapes = [
        (
            "encoder layer1 64>64 3x3",
            ConvShape::new(64, 64, 3, 3, 1, 1, 1),
            220,
            512,
        ),
        (
            "1/4 96>96 3x3",
            ConvShape::new(96, 96, 3, 3, 1, 1, 1),
            110,
            256,
        ),
        (
            "1/8 128>128 3x3",
            ConvShape::new(128, 128, 3, 3, 1, 1, 1),
            55,
            128,
        ),
        (
            "convc2 256>192 3x3",
            ConvShape::new(192, 256, 3, 3, 1, 1, 1),
            55,
            128,
        ),
        (
            "GRU z|r 384>256 1x5",
            ConvShape::new(256, 384, 1, 5, 1, 0, 2),
            55,
            128,
        ),
        (
            "GRU z|r 384>256 5x1",
            ConvShape::new(256, 384, 5, 1, 1, 2, 0),
            55,
            128,
        ),
        (
            "648>256 1x1",
            ConvShape::new(256, 648, 1, 1, 1, 0, 0),
            55,
            128,
        ),
        (
            "stem 3>64 7x7 s2",
            ConvShape::new(64, 3, 7, 7, 2, 3, 3),
            440,
            1024,
        ),
    ];
    println!("isa {isa}, 1 thread");
    let (mut sum32, mut sum16) = (0f64, 0f64);
    for (c, &(name, shape, h, w)) in shapes.iter().enumerate() {
        // Fewer rows than the network's (the same widths): short repetitions, of which the best is kept,
        // are less often disturbed by other processes.
        let row_macs = (w / shape.stride * shape.cout * shape.cin * shape.taps()) as f64;
        let h = h.min(((2e8 / row_macs) as usize * shape.stride).max(shape.kh + 4 * shape.stride));
        let p = Problem::new(shape, h, w, 3 + c as u64);
        let c32 = PackedConv::<f32>::pack(shape, &p.weight, Some(&p.bias));
        let c16 = PackedConv::<f16>::pack(shape, &p.weight, Some(&p.bias));
        let input16: Vec<f16> = p.input.iter().map(|&v| f16::from_f32(v)).collect();
        let (il, ol) = p.layouts();
        let macs = (ol.pixels() * shape.cout * shape.cin * shape.taps()) as f64;
        let (mut out32, mut out16) = (vec![0f32; ol.span()], vec![f16::ZERO; ol.span()]);
        let (mut t32, mut t16) = (f64::MAX, f64::MAX);
        let reps = 80;
        pool.install(|| {
            for _ in 0..reps {
                let start = std::time::Instant::now();
                conv2d(isa, c32.weights(), &p.input, il, &mut out32, ol, true);
                t32 = t32.min(start.elapsed().as_secs_f64());
                let start = std::time::Instant::now();
                conv2d(isa, c16.weights(), &input16, il, &mut out16, ol, true);
                t16 = t16.min(start.elapsed().as_secs_f64());
            }
        });
        let (g32, g16) = (macs / t32 / 1e9, macs / t16 / 1e9);
        sum32 += t32;
        sum16 += t16;
        println!(
            "{name:28} f32 {g32:6.1} GMAC/s  f16 {g16:6.1} GMAC/s  f16/f32 {:.2}",
            g16 / g32
        );
    }
    println!(
        "total time f32 {:.1} ms, f16 {:.1} ms, f16/f32 speed {:.2}",
        sum32 * 1e3,
        sum16 * 1e3,
        sum32 / sum16
    );
}

/// A tile taller than a register tile (what `conv_row` hands f16 on AVX-512) over a multi-block
/// reduction, starting from the stored outputs, against the scalar tile.
#[test]
fn tall_f16_tiles_match_the_scalar_tile() {
    use csflow::testing::kernels::{tile_pixels, Tap, Tile, NR};
    for isa in IsaToken::available() {
        for &(m, n, accumulate, relu) in &[(150, 32, true, false), (37, 19, false, true)] {
            if tile_pixels::<f16>(isa.isa()) < m {
                continue;
            }
            let a_step = 70;
            let taps = [
                Tap { a: 0, b: 0, k: 300 },
                Tap {
                    a: 5,
                    b: 300 * NR,
                    k: 7,
                },
                Tap {
                    a: 2,
                    b: 307 * NR,
                    k: 0,
                },
                Tap {
                    a: 1,
                    b: 307 * NR,
                    k: 129,
                },
            ];
            let input: Vec<f16> = values((m - 1) * a_step + 306, 1)
                .into_iter()
                .map(f16::from_f32)
                .collect();
            let panel: Vec<f16> = values(436 * NR, 2)
                .into_iter()
                .map(|v| f16::from_f32(v / 16.0))
                .collect();
            let bias = values(NR, 3);
            let start: Vec<f16> = values(m * 40, 4).into_iter().map(f16::from_f32).collect();
            let run = |isa: IsaToken, first: usize, rows: usize, out: &mut Vec<f16>| {
                Tile {
                    input: &input,
                    a_base: (first * a_step) as isize,
                    a_step,
                    taps: &taps,
                    panel: &panel,
                    bias: &bias,
                    out,
                    out_base: first * 40,
                    out_step: 40,
                    m: rows,
                    n,
                    accumulate,
                    relu,
                }
                .run(isa)
            };
            let mut got = start.clone();
            run(isa, 0, m, &mut got);
            let mut want = start.clone();
            (0..m).for_each(|i| run(IsaToken::SCALAR, i, 1, &mut want));
            for (i, (g, w)) in got.iter().zip(&want).enumerate() {
                let (g, w) = (g.to_f32(), w.to_f32());
                let tolerance = w.abs().max(6.1e-5) / 1024.0 + 1e-4;
                assert!((g - w).abs() <= tolerance, "{isa} m={m} [{i}]: {g} vs {w}");
            }
        }
    }
}

//! Kernel throughput, one thread: f32 against f16 `conv2d` on the network's main shapes (and int8,
//! direct and, where the shape has one, its exact Winograd form), and single
//! register tiles (f32, f16, int8).
//!
//!     cargo bench --bench kernels
//!
//! Figures vary with the machine's load: each is the best of many alternating repetitions.

#[path = "../tests/support/conv_problem.rs"]
mod conv_problem;

use conv_problem::Problem;
use csflow::testing::kernels::{conv2d, qwinograd_conv2d, ConvShape, IsaToken, Layout, PackedConv};
use csflow::testing::kernels::{
    q_rows_per_tile, quantize_multiplier, rows_per_tile, FloatElement, QTile, Quant, Requant, Tap,
    Tile, TileRows, NR,
};
use csflow::testing::kernels::{QConv, Q_SCRATCH};
use half::f16;
use std::time::Instant;

fn main() {
    conv_throughput();
    tile_throughput();
}

/// GMAC/s of f32 and f16 `conv2d` on the network's main shapes (widths and channels; a band of rows),
/// one thread, same run; the best of many alternating repetitions (the machine may be shared).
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
        // are less often disturbed by other processes. Output rows in twelves, a whole number of every
        // transform's tiles (2, 3, 4 or 6 rows), as the network's 55 nearly are.
        let row_macs = (w / shape.stride * shape.cout * shape.cin * shape.taps()) as f64;
        let rows = ((2e8 / row_macs) as usize).max(4).next_multiple_of(12);
        let h = h.min(rows * shape.stride);
        let p = Problem::new(shape, h, w, 3 + c as u64);
        let c32 = PackedConv::<f32>::pack(shape, &p.weight, Some(&p.bias));
        let c16 = PackedConv::<f16>::pack(shape, &p.weight, Some(&p.bias));
        let input16: Vec<f16> = p.input.iter().map(|&v| f16::from_f32(v)).collect();
        let (il, ol) = p.layouts();
        let macs = (ol.pixels() * shape.cout * shape.cin * shape.taps()) as f64;
        let (mut out32, mut out16) = (vec![0f32; ol.span()], vec![f16::ZERO; ol.span()]);
        let (c8, input8, il8) = int8_problem(&p);
        let mut out8 = vec![0u8; ol.span()];
        let transformed = c8.weights().stage.winograd().map(|w| QConv {
            w,
            bias: c8.weights().bias,
            requant: c8.weights().stage.requant(),
        });
        let mut q_scratch = vec![0i32; Q_SCRATCH];
        let (mut t32, mut t16, mut t8, mut t8w) = (f64::MAX, f64::MAX, f64::MAX, f64::MAX);
        let reps = 80;
        pool.install(|| {
            for _ in 0..reps {
                let start = std::time::Instant::now();
                conv2d(isa, c32.weights(), &p.input, il, &mut out32, ol, true);
                t32 = t32.min(start.elapsed().as_secs_f64());
                let start = std::time::Instant::now();
                conv2d(isa, c16.weights(), &input16, il, &mut out16, ol, true);
                t16 = t16.min(start.elapsed().as_secs_f64());
                let start = std::time::Instant::now();
                conv2d(isa, c8.weights(), &input8, il8, &mut out8, ol, true);
                t8 = t8.min(start.elapsed().as_secs_f64());
                if let Some(q) = transformed {
                    let start = std::time::Instant::now();
                    let rows = 0..ol.h;
                    qwinograd_conv2d(
                        isa,
                        q,
                        &input8,
                        il8,
                        &mut out8,
                        ol,
                        rows,
                        true,
                        &mut q_scratch,
                    );
                    t8w = t8w.min(start.elapsed().as_secs_f64());
                }
            }
        });
        let (g32, g16, g8) = (macs / t32 / 1e9, macs / t16 / 1e9, macs / t8 / 1e9);
        let winograd8 = match transformed {
            Some(_) => format!("  int8 exact Winograd {:6.1} GMAC/s", macs / t8w / 1e9),
            None => String::new(),
        };
        sum32 += t32;
        sum16 += t16;
        println!(
            "{name:28} f32 {g32:6.1} GMAC/s  f16 {g16:6.1} GMAC/s  f16/f32 {:.2}  int8 {g8:6.1} GMAC/s{winograd8}",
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

/// The problem's convolution in int8 (channels padded to fours, as the network stores them), with
/// its input codes and layout: codes and scales are arbitrary, only the throughput is measured.
fn int8_problem(p: &Problem) -> (PackedConv<u8>, Vec<u8>, Layout) {
    let cin = p.shape.cin.next_multiple_of(4);
    let shape = ConvShape { cin, ..p.shape };
    let codes: Vec<i8> = (0..shape.cout * cin * shape.taps())
        .map(|i| ((i * 7919) % 255) as i8)
        .collect();
    let out_q = vec![
        Quant {
            scale: 0.05,
            zero: 128
        };
        shape.cout
    ];
    let conv = PackedConv::pack_quantized(
        shape,
        &codes,
        &vec![1e-3; shape.cout],
        &vec![0; shape.cout],
        &vec![128; cin],
        &out_q,
    )
    .expect("representable multipliers");
    let il = Layout::dense(p.h, p.w, cin);
    let input = (0..il.span()).map(|i| ((i * 31) % 256) as u8).collect();
    (conv, input, il)
}

/// Single-thread throughput of one register tile (m = the ISA's rows per tile, n = 32, one tap of
/// `k`), f32 and f16 float tiles and the int8 tile, best of alternating repetitions.
fn tile_throughput() {
    for isa in IsaToken::available().filter(|isa| *isa != IsaToken::SCALAR) {
        let (mut a, mut b) = (0f64, 0f64);
        for _ in 0..15 {
            a = a.max(float_tile_gmacs::<f32>(isa));
            b = b.max(float_tile_gmacs::<f16>(isa));
        }
        println!(
            "{isa} tile m={} n=32 k=2304: f32 {a:.1} GMAC/s, f16 {b:.1} GMAC/s",
            rows_per_tile(isa.isa())
        );
    }
    for isa in IsaToken::available() {
        for k in [2304, 576] {
            let m = q_rows_per_tile(isa.isa());
            let (aligned, unaligned) = (int8_tile_gmacs(isa, k, 0), int8_tile_gmacs(isa, k, 16));
            println!(
                "{isa} int8 tile m={m} n=32 k={k}: {aligned:.1} GMAC/s (panel 64-byte aligned), {unaligned:.1} (16 bytes past)"
            );
        }
    }
}

fn float_tile_gmacs<T: FloatElement>(isa: IsaToken) -> f64 {
    let (m, k) = (rows_per_tile(isa.isa()), 2304);
    let encode = |i: usize| T::encode(((i * 7919) % 1000) as f32 / 1000.0 - 0.5, Quant::IDENTITY);
    let input: Vec<T> = (0..m * k).map(encode).collect();
    let panel: Vec<T> = (0..k * NR).map(|i| encode(i * 13)).collect();
    let (bias, mut out) = (vec![0.1f32; NR], vec![T::default(); m * NR]);
    let taps = [Tap { a: 0, b: 0, k }];
    let reps = 2000;
    let start = Instant::now();
    for _ in 0..reps {
        Tile {
            input: &input,
            taps: &taps,
            panel: &panel,
            bias: &bias,
            out: &mut out,
            rows: TileRows {
                a_base: 0,
                a_step: k,
                out_base: 0,
                out_step: NR,
                m,
                n: NR,
            },
            accumulate: false,
            relu: false,
        }
        .run(isa);
        std::hint::black_box(&mut out);
    }
    (reps * m * k * NR) as f64 / start.elapsed().as_secs_f64() / 1e9
}

/// The int8 tile with the panel `misalign` bytes past a 64-byte boundary; best of 15 short runs.
fn int8_tile_gmacs(isa: IsaToken, k: usize, misalign: usize) -> f64 {
    let m = q_rows_per_tile(isa.isa());
    let a_step = k + 64;
    let bytes = |n: usize, seed: usize| -> Vec<u8> {
        (0..n).map(|i| ((i * 7919 + seed) % 251) as u8).collect()
    };
    let input = bytes(m * a_step, 1);
    let panel_buf: Vec<i8> = bytes(k * NR + 128, 2)
        .into_iter()
        .map(|b| b as i8)
        .collect();
    let start = (64 - panel_buf.as_ptr() as usize % 64) % 64 + misalign;
    let panel = &panel_buf[start..start + k * NR];
    let (multiplier, shift) = quantize_multiplier(1e-4);
    let requant = Requant {
        multiplier: [multiplier; NR],
        shift: [shift; NR],
        zero: [100; NR],
        relu: true,
    };
    let taps = [Tap { a: 0, b: 0, k }];
    let mut out = vec![0u8; m * NR];
    let reps = (400_000_000 / (m * NR * k)).max(1);
    let mut tile = QTile {
        input: &input,
        taps: &taps,
        panel,
        bias: &[0; NR],
        requant: &requant,
        out: &mut out,
        rows: TileRows {
            a_base: 0,
            a_step,
            out_base: 0,
            out_step: NR,
            m,
            n: NR,
        },
    };
    let mut best = f64::INFINITY;
    for _ in 0..15 {
        let start = Instant::now();
        for _ in 0..reps {
            tile.run(isa);
            std::hint::black_box(&mut tile.out);
        }
        best = best.min(start.elapsed().as_secs_f64());
    }
    (reps * m * NR * k) as f64 / best / 1e9
}

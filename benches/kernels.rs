//! Kernel throughput: f32 against f16 `conv2d` on the network's main shapes, one thread.
//!
//!     cargo bench --bench kernels
//!
//! Figures vary with the machine's load: each is the best of many alternating repetitions.

#[path = "../tests/support/conv_problem.rs"]
mod conv_problem;

use conv_problem::Problem;
use csflow::testing::kernels::{conv2d, ConvShape, IsaToken, PackedConv};
use half::f16;

fn main() {
    conv_throughput();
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

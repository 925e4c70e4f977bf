//! f16 convolutions on the network's shapes: accuracy against f32 on the same (f16-representable)
//! data. (Their throughput against f32: `cargo bench --bench kernels`.)

#[path = "support/conv_problem.rs"]
mod conv_problem;

use conv_problem::{values, Problem};
use csflow::testing::kernels::{ConvShape, IsaToken, PackedConv};
use half::f16;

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

/// A tile taller than a register tile (what `conv_row` hands every tile: a row's whole interior; f16 on
/// AVX-512 runs it in `wide_avx512`) over a multi-block reduction, starting from the stored outputs,
/// against the scalar tile one pixel at a time.
#[test]
fn tall_f16_tiles_match_the_scalar_tile() {
    use csflow::testing::kernels::{Tap, Tile, TileRows, NR};
    for isa in IsaToken::available() {
        for &(m, n, accumulate, relu) in &[(150, 32, true, false), (37, 19, false, true)] {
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
                    taps: &taps,
                    panel: &panel,
                    bias: &bias,
                    out,
                    rows: TileRows {
                        a_base: (first * a_step) as isize,
                        a_step,
                        out_base: first * 40,
                        out_step: 40,
                        m: rows,
                        n,
                    },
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

/// A convolution run a band of rows at a time (`conv2d_rows`, as the encoders run theirs) writes the
/// same bytes as the whole convolution, border columns included, for bands that start past row 0.
#[test]
fn row_bands_match_the_whole_convolution() {
    use csflow::testing::kernels::conv2d_rows;
    for (c, &(shape, h, w)) in [
        (ConvShape::new(64, 3, 7, 7, 2, 3, 3), 19, 30),
        (ConvShape::new(48, 96, 1, 5, 1, 0, 2), 11, 21),
        (ConvShape::new(40, 64, 5, 1, 1, 2, 0), 13, 9),
    ]
    .iter()
    .enumerate()
    {
        let p = Problem::new(shape, h, w, 31 + c as u64);
        let c16 = PackedConv::<f16>::pack(shape, &p.weight, Some(&p.bias));
        let input: Vec<f16> = p.input.iter().map(|&v| f16::from_f32(v)).collect();
        let (il, ol) = p.layouts();
        let row_len = ol.w * ol.stride;
        for isa in IsaToken::available() {
            let whole = p.run_f16(isa, &c16, &input, true);
            for band in [1, 3, 4] {
                let mut banded = vec![f16::NAN; ol.span()];
                for (b, out) in banded.chunks_mut(band * row_len).enumerate() {
                    let rows = b * band..((b + 1) * band).min(ol.h);
                    conv2d_rows(isa, c16.weights(), &input, il, out, ol, rows, true);
                }
                let differ = whole
                    .iter()
                    .zip(&banded)
                    .position(|(a, b)| a.to_bits() != b.to_bits());
                assert_eq!(differ, None, "{isa} {shape:?} in bands of {band} rows");
            }
        }
    }
}

//! Every ISA path of each compute kernel against the scalar reference, and the scalar reference against
//! a direct textbook loop, on odd shapes with tails in every dimension.

use csflow::testing::kernels::dot;
use csflow::testing::kernels::{conv2d, ConvShape, IsaToken, Layout, PackedConv, Quant};
use csflow::Isa;

/// A small deterministic generator (xorshift), values in [-1, 1).
struct Rng(u64);
impl Rng {
    fn next(&mut self) -> f32 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        (self.0 >> 40) as f32 / (1u64 << 23) as f32 - 1.0
    }
    fn vec(&mut self, n: usize) -> Vec<f32> {
        (0..n).map(|_| self.next()).collect()
    }
}

/// `out[y][x][o] = b[o] + Σ w[o][i][ky][kx] · in[y·s + ky − p][x·s + kx − p][i]` with zero padding, in f64.
fn direct(
    s: &ConvShape,
    w: &[f32],
    b: &[f32],
    input: &[f32],
    il: Layout,
    oh: usize,
    ow: usize,
) -> Vec<f64> {
    let mut out = vec![0f64; oh * ow * s.cout];
    for y in 0..oh {
        for x in 0..ow {
            for o in 0..s.cout {
                let mut acc = b[o] as f64;
                for ky in 0..s.kh {
                    for kx in 0..s.kw {
                        let (iy, ix) = (
                            (y * s.stride + ky) as isize - s.pad_h as isize,
                            (x * s.stride + kx) as isize - s.pad_w as isize,
                        );
                        if iy < 0 || ix < 0 || iy >= il.h as isize || ix >= il.w as isize {
                            continue;
                        }
                        for i in 0..s.cin {
                            let v = input[il.at(iy as usize, ix as usize) + i] as f64;
                            acc += v * w[((o * s.cin + i) * s.kh + ky) * s.kw + kx] as f64;
                        }
                    }
                }
                out[(y * ow + x) * s.cout + o] = acc;
            }
        }
    }
    out
}

#[test]
fn convolutions_match_direct_loops_on_every_isa() {
    let mut rng = Rng(0x9e3779b97f4a7c15);
    // (cout, cin, kh, kw, stride, pad_h, pad_w, h, w, extra input channels around the view)
    let cases = [
        (64, 3, 7, 7, 2, 3, 3, 21, 27, 0),
        (37, 19, 3, 3, 1, 1, 1, 9, 13, 0),
        (33, 17, 3, 3, 2, 1, 1, 11, 14, 5),
        (96, 64, 1, 1, 2, 0, 0, 10, 9, 0),
        (2, 40, 3, 3, 1, 1, 1, 7, 11, 3),
        (130, 70, 1, 5, 1, 0, 2, 5, 23, 0),
        (64, 45, 5, 1, 1, 2, 0, 12, 6, 7),
        (126, 256, 3, 3, 1, 1, 1, 6, 17, 0),
        (5, 300, 1, 1, 1, 0, 0, 3, 29, 11),
    ];
    for (cout, cin, kh, kw, stride, pad_h, pad_w, h, w, extra) in cases {
        let shape = ConvShape::new(cout, cin, kh, kw, stride, pad_h, pad_w);
        let weights = rng.vec(cout * cin * kh * kw);
        let bias = rng.vec(cout);
        let conv = PackedConv::<f32>::pack(shape, &weights, Some(&bias));
        let il = Layout {
            h,
            w,
            c: cin,
            stride: cin + extra,
            offset: extra / 2,
            q: Quant::IDENTITY,
        };
        let input = rng.vec(il.span());
        let (oh, ow) = shape.output_size(h, w);
        let expected = direct(&shape, &weights, &bias, &input, il, oh, ow);
        // Output written into a channel range of a wider buffer, whose other channels must survive.
        let ol = Layout {
            h: oh,
            w: ow,
            c: cout,
            stride: cout + 3,
            offset: 1,
            q: Quant::IDENTITY,
        };
        for isa in IsaToken::available() {
            for relu in [false, true] {
                let mut out = vec![7.0f32; ol.span()];
                conv2d(isa, conv.weights(), &input, il, &mut out, ol, relu);
                for p in 0..oh * ow {
                    for o in 0..ol.stride {
                        let got = out[p * ol.stride + o];
                        if o < ol.offset || o >= ol.offset + cout {
                            assert_eq!(got, 7.0, "{isa}: channel {o} outside the view was written");
                            continue;
                        }
                        let want = expected[p * cout + o - ol.offset];
                        let want = if relu { want.max(0.0) } else { want };
                        let tolerance = 1e-5 * (cin * kh * kw) as f64;
                        assert!(
                            (got as f64 - want).abs() <= tolerance,
                            "{isa} {shape:?} pixel {p} channel {o}: {got} vs {want}"
                        );
                    }
                }
            }
        }
    }
}

#[test]
fn simd_convolutions_match_the_scalar_reference_closely() {
    let mut rng = Rng(42);
    let shape = ConvShape::new(192, 256, 3, 3, 1, 1, 1);
    let conv = PackedConv::pack(shape, &rng.vec(192 * 256 * 9), Some(&rng.vec(192)));
    let l = Layout::dense(13, 37, 256);
    let input = rng.vec(l.span());
    let ol = Layout::dense(13, 37, 192);
    let mut reference = vec![0f32; ol.span()];
    conv2d(
        IsaToken::SCALAR,
        conv.weights(),
        &input,
        l,
        &mut reference,
        ol,
        false,
    );
    let scale = reference.iter().map(|v| v.abs()).fold(0f32, f32::max);
    for isa in IsaToken::available() {
        let mut out = vec![0f32; ol.span()];
        conv2d(isa, conv.weights(), &input, l, &mut out, ol, false);
        let err = out
            .iter()
            .zip(&reference)
            .map(|(a, b)| (a - b).abs())
            .fold(0f32, f32::max);
        assert!(
            err <= 2e-6 * scale,
            "{isa}: max difference {err} on values up to {scale}"
        );
    }
}

#[test]
fn dot_products_match_on_every_isa() {
    let mut rng = Rng(7);
    for n in [0, 1, 7, 8, 15, 16, 17, 31, 63, 64, 65, 100, 256, 259] {
        let (a, b) = (rng.vec(n), rng.vec(n));
        let exact: f64 = a.iter().zip(&b).map(|(x, y)| *x as f64 * *y as f64).sum();
        for isa in IsaToken::available() {
            let got = dot(isa, &a, &b) as f64;
            assert!(
                (got - exact).abs() <= 1e-5 * (n as f64).max(1.0),
                "{isa} n={n}: {got} vs {exact}"
            );
        }
    }
}

#[test]
fn isa_cap_is_honoured() {
    assert_eq!(Isa::resolve(Some(Isa::Scalar)).unwrap(), Isa::Scalar);
    assert!(Isa::resolve(None).unwrap() <= Isa::detected());
    assert_eq!(Isa::parse("AVX2"), Some(Isa::Avx2));
    assert_eq!(Isa::parse("sse"), None);
}

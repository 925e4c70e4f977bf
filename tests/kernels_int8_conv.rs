//! The int8 convolution driver (`conv2d::<u8>`: tap runs, zero-point corrections for taps inside the
//! image, requantization) against a direct integer loop, and the dot-product convolution against a
//! direct float loop, on every ISA, with padding, strides, tails and channel-range views.

use csflow::testing::kernels::{channels_last, dot_conv, DotConv};
use csflow::testing::kernels::{conv2d, ConvShape, IsaToken, Layout, PackedConv, Quant};
use csflow::testing::kernels::{quantize_multiplier, requantize};

struct Rng(u64);
impl Rng {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        self.0
    }
    fn below(&mut self, n: u64) -> u64 {
        self.next() % n
    }
    fn unit(&mut self) -> f32 {
        (self.next() >> 40) as f32 / (1u64 << 24) as f32
    }
}

#[test]
fn int8_convolutions_match_a_direct_integer_loop_on_every_isa() {
    let mut rng = Rng(0x2545f4914f6cdd1d);
    // (cout, cin, kh, kw, stride, pad_h, pad_w, h, w, extra output channels around the view)
    let cases = [
        (64, 4, 7, 7, 2, 3, 3, 19, 23, 0),
        (37, 16, 3, 3, 1, 1, 1, 9, 13, 3),
        (33, 20, 3, 3, 2, 1, 1, 11, 14, 0),
        (96, 64, 1, 1, 2, 0, 0, 10, 9, 5),
        (130, 384, 1, 5, 1, 0, 2, 5, 23, 0),
        (64, 44, 5, 1, 1, 2, 0, 12, 6, 1),
        (5, 256, 3, 3, 1, 1, 1, 4, 7, 0),
    ];
    for (cout, cin, kh, kw, stride, pad_h, pad_w, h, w, extra) in cases {
        let shape = ConvShape::new(cout, cin, kh, kw, stride, pad_h, pad_w);
        let taps = kh * kw;
        let codes: Vec<i8> = (0..cout * cin * taps)
            .map(|_| (rng.below(255) as i32 - 127) as i8)
            .collect();
        let bias: Vec<i32> = (0..cout).map(|_| rng.below(20001) as i32 - 10000).collect();
        let w_scale: Vec<f32> = (0..cout).map(|_| 1e-4 + 1e-3 * rng.unit()).collect();
        // Two input channel groups with different zero points, as in the GRU's concatenated input.
        let zeros: Vec<i32> = (0..cin)
            .map(|i| if i < cin / 2 { 0 } else { 131 })
            .collect();
        // One output quantization per channel (as before instance norm).
        let out_q: Vec<Quant> = (0..cout)
            .map(|_| Quant {
                scale: 0.02 + 0.06 * rng.unit(),
                zero: rng.below(256) as i32,
            })
            .collect();
        let conv = PackedConv::pack_quantized(shape, &codes, &w_scale, &bias, &zeros, &out_q)
            .expect("representable multipliers");
        let il = Layout::dense(h, w, cin);
        let input: Vec<u8> = (0..il.span()).map(|_| rng.below(256) as u8).collect();
        let (oh, ow) = shape.output_size(h, w);
        let ol = Layout {
            stride: cout + extra,
            offset: extra / 2,
            ..Layout::dense(oh, ow, cout)
        };
        for relu in [false, true] {
            let expected = |y: usize, x: usize, o: usize| -> u8 {
                let mut acc = bias[o] as i64;
                for ky in 0..kh {
                    for kx in 0..kw {
                        let iy = (y * stride + ky) as isize - pad_h as isize;
                        let ix = (x * stride + kx) as isize - pad_w as isize;
                        if iy < 0 || ix < 0 || iy >= h as isize || ix >= w as isize {
                            continue;
                        }
                        for i in 0..cin {
                            let a =
                                input[il.at(iy as usize, ix as usize) + i] as i64 - zeros[i] as i64;
                            acc += a * codes[((o * cin + i) * kh + ky) * kw + kx] as i64;
                        }
                    }
                }
                let q = out_q[o];
                let (m, s) = quantize_multiplier(w_scale[o] as f64 / q.scale as f64);
                let v = q.zero + requantize(acc as i32, m, s);
                v.clamp(if relu { q.zero } else { 0 }, 255) as u8
            };
            for isa in IsaToken::available() {
                let mut out = vec![7u8; ol.span()];
                conv2d(isa, conv.weights(), &input, il, &mut out, ol, relu);
                for y in 0..oh {
                    for x in 0..ow {
                        for o in 0..cout {
                            assert_eq!(
                                out[ol.at(y, x) + o],
                                expected(y, x, o),
                                "{isa} {shape:?} relu={relu} at ({y}, {x}, {o})"
                            );
                        }
                        let px = (y * ow + x) * ol.stride;
                        assert!(out[px..px + ol.offset].iter().all(|&v| v == 7));
                    }
                }
            }
        }
    }
}

#[test]
fn dot_convolutions_match_a_direct_loop_on_every_isa() {
    let mut rng = Rng(0x9e3779b97f4a7c15);
    for (cout, cin, k, h, w) in [(2, 256, 3, 7, 9), (3, 17, 3, 5, 4), (40, 256, 1, 6, 5)] {
        let shape = ConvShape::new(cout, cin, k, k, 1, k / 2, k / 2);
        let weight: Vec<f32> = (0..cout * cin * k * k).map(|_| rng.unit() - 0.5).collect();
        let bias: Vec<f32> = (0..cout).map(|_| rng.unit()).collect();
        let il = Layout::dense(h, w, cin);
        let input: Vec<f32> = (0..il.span()).map(|_| rng.unit() - 0.5).collect();
        let reordered = channels_last(&shape, &weight);
        let ones = vec![Quant::IDENTITY; cout];
        let conv = DotConv {
            shape,
            weights: &reordered,
            weight_q: &ones,
            bias: Some(&bias),
        };
        let ol = Layout::dense(h, w, cout);
        for isa in IsaToken::available() {
            let mut out = vec![0f32; ol.span()];
            dot_conv(isa, conv, &input, il, &mut out, ol);
            for y in 0..h {
                for x in 0..w {
                    for o in 0..cout {
                        let mut acc = bias[o] as f64;
                        for ky in 0..k {
                            for kx in 0..k {
                                let (iy, ix) = (y + ky, x + kx);
                                let (iy, ix) = (
                                    iy as isize - (k / 2) as isize,
                                    ix as isize - (k / 2) as isize,
                                );
                                if iy < 0 || ix < 0 || iy >= h as isize || ix >= w as isize {
                                    continue;
                                }
                                for i in 0..cin {
                                    acc += input[il.at(iy as usize, ix as usize) + i] as f64
                                        * weight[((o * cin + i) * k + ky) * k + kx] as f64;
                                }
                            }
                        }
                        let got = out[ol.at(y, x) + o] as f64;
                        assert!(
                            (got - acc).abs() < 1e-4,
                            "{isa} {shape:?} ({y},{x},{o}): {got} vs {acc}"
                        );
                    }
                }
            }
        }
    }
}

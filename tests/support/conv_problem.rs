//! A convolution problem on f16-representable data, shared by tests/kernels_f16_conv.rs and
//! benches/kernels.rs (included with `#[path]`; not a test target of its own).
#![allow(dead_code)]

use csflow::testing::kernels::{conv2d, ConvShape, IsaToken, Layout, PackedConv};
use half::f16;

/// Deterministic values in [-1, 1), already f16-representable so both precisions see the same reals.
pub fn values(n: usize, seed: u64) -> Vec<f32> {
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

pub struct Problem {
    pub shape: ConvShape,
    pub h: usize,
    pub w: usize,
    pub input: Vec<f32>,
    pub weight: Vec<f32>,
    pub bias: Vec<f32>,
}

impl Problem {
    pub fn new(shape: ConvShape, h: usize, w: usize, seed: u64) -> Problem {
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

    pub fn layouts(&self) -> (Layout, Layout) {
        let (oh, ow) = self.shape.output_size(self.h, self.w);
        (
            Layout::dense(self.h, self.w, self.shape.cin),
            Layout::dense(oh, ow, self.shape.cout),
        )
    }

    pub fn run_f32(&self, isa: IsaToken, conv: &PackedConv<f32>, relu: bool) -> Vec<f32> {
        let (il, ol) = self.layouts();
        let mut out = vec![0f32; ol.span()];
        conv2d(isa, conv.weights(), &self.input, il, &mut out, ol, relu);
        out
    }

    pub fn run_f16(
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

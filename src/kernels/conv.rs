//! 2-D convolution of a channels-last tensor as an implicit matrix product: no im2col buffer, each output
//! row is a set of register tiles whose reduction runs over the kernel taps that fall inside the image.

use super::isa::Isa;
use super::layout::Layout;
use super::microkernel::{rows_per_tile, Tap, Tile, NR};
use rayon::prelude::*;
use tinyvec::ArrayVec;

/// Geometry of a convolution (square strides, per-axis zero padding).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ConvShape {
    pub cout: usize,
    pub cin: usize,
    pub kh: usize,
    pub kw: usize,
    pub stride: usize,
    pub pad_h: usize,
    pub pad_w: usize,
}

impl ConvShape {
    pub const fn new(
        cout: usize,
        cin: usize,
        kh: usize,
        kw: usize,
        stride: usize,
        pad_h: usize,
        pad_w: usize,
    ) -> Self {
        ConvShape {
            cout,
            cin,
            kh,
            kw,
            stride,
            pad_h,
            pad_w,
        }
    }

    /// Output rows and columns for an input of `h × w` (PyTorch's floor formula).
    pub const fn output_size(&self, h: usize, w: usize) -> (usize, usize) {
        (
            (h + 2 * self.pad_h - self.kh) / self.stride + 1,
            (w + 2 * self.pad_w - self.kw) / self.stride + 1,
        )
    }

    pub const fn taps(&self) -> usize {
        self.kh * self.kw
    }
}

/// Convolution weights packed for the tiles: output channels in panels of `NR`; inside a panel, for each
/// tap `(ky, kx)` and input channel, one row of `NR` weights (zero beyond `cout`).
#[derive(Clone, Debug)]
pub struct PackedConv {
    pub shape: ConvShape,
    panels: Vec<f32>,
    bias: Vec<f32>,
}

/// Packed weights as the kernel reads them: owned by a `PackedConv`, or packed at run time into arena
/// scratch (the strip-correlation keys).
#[derive(Clone, Copy, Debug)]
pub struct ConvWeights<'a> {
    pub shape: ConvShape,
    pub panels: &'a [f32],
    pub bias: &'a [f32],
}

/// Elements of the panels for `shape` (bias excluded).
pub const fn packed_len(shape: &ConvShape) -> usize {
    shape.cout.div_ceil(NR) * shape.taps() * shape.cin * NR
}

/// Elements of the zero-padded bias for `cout` channels.
pub const fn packed_bias_len(cout: usize) -> usize {
    cout.div_ceil(NR) * NR
}

/// Packs `weight` (PyTorch order `[cout, cin, kh, kw]`) into `panels` (`packed_len` elements).
pub fn pack_into(shape: &ConvShape, weight: &[f32], panels: &mut [f32]) {
    let ConvShape {
        cout, cin, kh, kw, ..
    } = *shape;
    assert_eq!(
        weight.len(),
        cout * cin * kh * kw,
        "weight size does not match {shape:?}"
    );
    let panel_len = shape.taps() * cin * NR;
    let panels = &mut panels[..packed_len(shape)];
    panels.fill(0.0);
    for (o, filter) in weight.chunks_exact(cin * kh * kw).enumerate() {
        let (p, j) = (o / NR, o % NR);
        for (i, plane) in filter.chunks_exact(kh * kw).enumerate() {
            for (tap, &v) in plane.iter().enumerate() {
                panels[p * panel_len + (tap * cin + i) * NR + j] = v;
            }
        }
    }
}

impl PackedConv {
    /// `weight` in PyTorch order `[cout, cin, kh, kw]`; `bias` of `cout` values, or none for zero.
    pub fn pack(shape: ConvShape, weight: &[f32], bias: Option<&[f32]>) -> PackedConv {
        let mut panels = vec![0f32; packed_len(&shape)];
        pack_into(&shape, weight, &mut panels);
        let mut padded_bias = vec![0f32; packed_bias_len(shape.cout)];
        if let Some(b) = bias {
            assert_eq!(b.len(), shape.cout);
            padded_bias[..shape.cout].copy_from_slice(b);
        }
        PackedConv {
            shape,
            panels,
            bias: padded_bias,
        }
    }

    /// One convolution computing `a`'s outputs followed by `b`'s (same input, same geometry), so that two
    /// branches reading one tensor run as one wider matrix product.
    pub fn concat_outputs(a: &PackedConv, b: &PackedConv) -> PackedConv {
        let s = a.shape;
        assert!(
            s.cout % NR == 0
                && ConvShape {
                    cout: b.shape.cout,
                    ..s
                } == b.shape,
            "outputs cannot be concatenated"
        );
        let shape = ConvShape {
            cout: s.cout + b.shape.cout,
            ..s
        };
        let panels = [a.panels.as_slice(), &b.panels].concat();
        let bias = [a.bias.as_slice(), &b.bias].concat();
        PackedConv {
            shape,
            panels,
            bias,
        }
    }

    /// Multiplies weights and bias by `factor` (the reference's constant output scalings).
    pub fn scale(&mut self, factor: f32) {
        self.panels
            .iter_mut()
            .chain(&mut self.bias)
            .for_each(|v| *v *= factor);
    }

    pub fn weights(&self) -> ConvWeights<'_> {
        ConvWeights {
            shape: self.shape,
            panels: &self.panels,
            bias: &self.bias,
        }
    }

    pub fn bytes(&self) -> usize {
        (self.panels.len() + self.bias.len()) * std::mem::size_of::<f32>()
    }
}

impl ConvWeights<'_> {
    fn panel(&self, p: usize) -> (&[f32], &[f32]) {
        let len = self.shape.taps() * self.shape.cin * NR;
        (
            &self.panels[p * len..(p + 1) * len],
            &self.bias[p * NR..(p + 1) * NR],
        )
    }
}

/// `out = act(conv(input))` with output channels written into `out_layout`'s channel range.
pub fn conv2d(
    isa: Isa,
    conv: ConvWeights,
    input: &[f32],
    il: Layout,
    out: &mut [f32],
    ol: Layout,
    relu: bool,
) {
    let s = conv.shape;
    assert_eq!(il.c, s.cin, "input channels");
    assert_eq!(ol.c, s.cout, "output channels");
    assert_eq!((ol.h, ol.w), s.output_size(il.h, il.w), "output size");
    assert!(input.len() >= il.span() && out.len() >= ol.span());
    let row_len = ol.w * ol.stride;
    out[..ol.h * row_len]
        .par_chunks_mut(row_len)
        .enumerate()
        .for_each(|(oy, row)| {
            conv_row(isa, conv, input, il, row, ol, oy, relu);
        });
}

/// Output columns whose every kernel column lands inside the input.
fn interior_columns(s: &ConvShape, in_w: usize, out_w: usize) -> (usize, usize) {
    let lo = s.pad_w.div_ceil(s.stride).min(out_w);
    let hi = if in_w + s.pad_w >= s.kw {
        ((in_w + s.pad_w - s.kw) / s.stride + 1).min(out_w)
    } else {
        0
    };
    (lo, hi.max(lo))
}

/// The reduction runs for output pixel `(oy, ox)`: one per valid kernel row when input pixels are packed
/// back to back (the valid kernel columns are then one contiguous run), else one per valid tap. Offsets
/// are relative to the pixel's origin `ox · stride` pixels into the input.
fn taps_for(s: &ConvShape, il: Layout, oy: usize, ox: usize) -> ArrayVec<[Tap; 49]> {
    let mut taps = ArrayVec::new();
    let x_origin = (ox * s.stride) as isize - s.pad_w as isize;
    let kx0 = (-x_origin).max(0) as usize;
    let kx1 = ((il.w as isize - x_origin).max(0) as usize).min(s.kw);
    let merge = il.stride == il.c;
    for ky in 0..s.kh {
        let iy = (oy * s.stride + ky) as isize - s.pad_h as isize;
        if iy < 0 || iy >= il.h as isize {
            continue;
        }
        let row = (iy as usize * il.w * il.stride + il.offset) as isize;
        let mut push = |kx: usize, count: usize| {
            taps.push(Tap {
                a: row + (kx as isize - s.pad_w as isize) * il.stride as isize,
                b: (ky * s.kw + kx) * s.cin * NR,
                k: count * s.cin,
            })
        };
        if merge && kx0 < kx1 {
            push(kx0, kx1 - kx0);
        } else {
            (kx0..kx1).for_each(|kx| push(kx, 1));
        }
    }
    taps
}

/// Reduction length per block: a block's weight rows (`KC × NR` floats, 24 KiB) stay in L1 while every
/// tile of the output row uses them.
const KC: usize = 192;

/// Splits taps into pieces of at most `KC` and groups consecutive pieces into blocks of at most `KC`.
/// Returns the pieces and the end index of each block (at least one block).
fn blocked(taps: &[Tap]) -> (ArrayVec<[Tap; 128]>, ArrayVec<[usize; 64]>) {
    let mut pieces = ArrayVec::new();
    let mut ends = ArrayVec::new();
    let mut in_block = 0;
    for tap in taps {
        let mut done = 0;
        while done < tap.k {
            if in_block == KC {
                ends.push(pieces.len());
                in_block = 0;
            }
            let k = (tap.k - done).min(KC - in_block);
            pieces.push(Tap {
                a: tap.a + done as isize,
                b: tap.b + done * NR,
                k,
            });
            done += k;
            in_block += k;
        }
    }
    // A row with no taps (all kernel rows outside the input) is one empty block: its outputs are the bias.
    if in_block > 0 || ends.is_empty() {
        ends.push(pieces.len());
    }
    (pieces, ends)
}

#[allow(clippy::too_many_arguments)]
fn conv_row(
    isa: Isa,
    conv: ConvWeights,
    input: &[f32],
    il: Layout,
    row: &mut [f32],
    ol: Layout,
    oy: usize,
    relu: bool,
) {
    let s = &conv.shape;
    let mr = rows_per_tile(isa);
    let (lo, hi) = interior_columns(s, il.w, ol.w);
    let (pieces, ends) = blocked(&taps_for(s, il, oy, lo.min(ol.w.saturating_sub(1))));
    let a_step = s.stride * il.stride;
    for p in 0..s.cout.div_ceil(NR) {
        let (panel, bias) = conv.panel(p);
        let n = (s.cout - p * NR).min(NR);
        let mut tile = |ox: usize, m: usize, taps: &[Tap], accumulate: bool, relu: bool| {
            Tile {
                input,
                a_base: (ox * a_step) as isize,
                a_step,
                taps,
                panel,
                bias,
                out: &mut *row,
                out_base: ox * ol.stride + ol.offset + p * NR,
                out_step: ol.stride,
                m,
                n,
                accumulate,
                relu,
            }
            .run(isa)
        };
        let mut start = 0;
        for (b, &end) in ends.iter().enumerate() {
            let block = &pieces[start..end];
            let mut ox = lo;
            while ox < hi {
                let m = (hi - ox).min(mr);
                tile(ox, m, block, b > 0, relu && end == pieces.len());
                ox += m;
            }
            start = end;
        }
        for ox in (0..lo).chain(hi..ol.w) {
            tile(ox, 1, &taps_for(s, il, oy, ox), false, relu);
        }
    }
}

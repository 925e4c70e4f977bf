//! 2-D convolution of a channels-last tensor as an implicit matrix product: no im2col buffer, each output
//! row is a set of register tiles whose reduction runs over the kernel taps that fall inside the image.

use super::element::{Element, Pod, Quant};
use super::isa::{Isa, IsaToken};
use super::layout::Layout;
use super::microkernel::{rows_per_tile, Tile};
use super::qpack::{pack_int8_into, zero_sums_into};
use super::qtile::{q_rows_per_tile, QTile};
use super::qwinograd::{qwinograd_conv2d, QConv, QWinograd};
use super::requant::{checked_multiplier, Requant};
use super::shape::{blocked, packed_bias_len, packed_len, ConvShape, Tap, TileRows, NR};
use super::simd::FloatElement;
use super::winograd::{winograd_conv2d, Winograd};
use half::f16;
use rayon::prelude::*;
use std::ops::Range;
use tinyvec::ArrayVec;

/// A stored element type the convolutions run on, with what its weights, biases and output stage are.
pub trait ConvElement: Element + Pod {
    type Weight: Pod + Default + Send + Sync + std::fmt::Debug;
    type Bias: Pod + Default + Send + Sync + std::fmt::Debug;
    /// Input channels must be a multiple of this (the int8 tile reads four at a time).
    const CHANNEL_MULTIPLE: usize;
    /// Whether long reductions are split into blocks whose partial sums wait in the output: only where
    /// the output holds partial sums exactly (f32).
    const BLOCKED: bool;
    /// What a packed convolution carries besides weights and bias: nothing for the float types; each
    /// panel's requantization and zero-point sums for int8 (`Int8Stage`).
    type Stage: Stage;
    /// Output pixels of one register tile. A tile takes any number of pixels and runs them as
    /// register tiles; the edge columns go in bands of this height, so that the bands run in parallel.
    fn rows_per_tile(isa: Isa) -> usize;
    /// What every tile of panel `p` over the same taps shares (int8: the zero-point corrected bias).
    type Prepared;
    fn prepare(conv: &ConvWeights<Self>, p: usize, taps: &[Tap], relu: bool) -> Self::Prepared;
    /// The scratch element of the transformed form (`winograd::SCRATCH` of them).
    type Scratch: Pod;
    /// Whether `conv` has a transformed (Winograd) form that `isa` runs instead of the direct tiles.
    /// The scalar path is the reference and always runs the direct convolution.
    fn runs_transformed(conv: &ConvWeights<Self>, isa: Isa) -> bool;
    /// `conv2d_rows` by the transformed form (when `runs_transformed`).
    #[allow(clippy::too_many_arguments)]
    fn run_transformed(
        isa: IsaToken,
        conv: ConvWeights<Self>,
        input: &[Self],
        il: Layout,
        out: &mut [Self],
        ol: Layout,
        rows: Range<usize>,
        relu: bool,
        scratch: &mut [Self::Scratch],
    );
    /// Runs one register tile of panel `p`.
    fn tile(
        isa: IsaToken,
        conv: &ConvWeights<Self>,
        p: usize,
        prepared: &Self::Prepared,
        span: TileSpan<Self>,
    );
}

/// The per-type part of a packed convolution, concatenated with the outputs (`concat_outputs`).
pub trait Stage: Clone + Default + Send + Sync + std::fmt::Debug {
    fn concat(&self, other: &Self) -> Self;
}

impl Stage for () {
    fn concat(&self, _: &()) {}
}

/// An int8 convolution's output stage: each panel's requantization and, per panel and tap, the weight
/// sums times the input zero points that the taps inside the image subtract; and its exact
/// transformed form, when it has one (`qwinograd`).
#[derive(Clone, Debug, Default)]
pub struct Int8Stage {
    requant: Vec<Requant>,
    zero_sums: Vec<i32>,
    winograd: Option<Box<QWinograd>>,
}

impl Int8Stage {
    pub fn requant(&self) -> &[Requant] {
        &self.requant
    }

    pub fn winograd(&self) -> Option<&QWinograd> {
        self.winograd.as_deref()
    }
}

impl Stage for Int8Stage {
    fn concat(&self, other: &Int8Stage) -> Int8Stage {
        Int8Stage {
            requant: [self.requant.as_slice(), &other.requant].concat(),
            zero_sums: [self.zero_sums.as_slice(), &other.zero_sums].concat(),
            winograd: match (&self.winograd, &other.winograd) {
                (Some(x), Some(y)) => QWinograd::concat(x, y).map(Box::new),
                _ => None,
            },
        }
    }
}

/// The output stage before a panel's requantization is set.
pub const NO_REQUANT: Requant = Requant {
    multiplier: [0; NR],
    shift: [31; NR],
    zero: [0; NR],
    relu: false,
};

/// The part of a tile the row driver chooses: which pixels, which taps, where the result goes.
pub struct TileSpan<'a, T> {
    pub input: &'a [T],
    pub taps: &'a [Tap],
    pub out: &'a mut [T],
    pub rows: TileRows,
    pub accumulate: bool,
    pub relu: bool,
}

/// Convolution weights packed for the tiles: output channels in panels of `NR`; inside a panel, for each
/// tap `(ky, kx)` and input channel, one row of `NR` weights (zero beyond `cout`; int8 interleaves four
/// rows, see `qtile`), and the type's `Stage` (int8: requantization and zero-point sums).
#[derive(Clone, Debug)]
pub struct PackedConv<T: ConvElement> {
    pub shape: ConvShape,
    panels: Panels<T::Weight>,
    bias: Vec<T::Bias>,
    stage: T::Stage,
    /// The Winograd form of a float stride-1 convolution (see `winograd`), which the fast paths run.
    winograd: Option<Box<Winograd>>,
    /// Quantization of the output (identity for floats).
    pub out_q: Quant,
}

/// Packed weights as the kernel reads them, borrowed from a `PackedConv`.
#[derive(Debug)]
pub struct ConvWeights<'a, T: ConvElement> {
    pub shape: ConvShape,
    pub panels: &'a [T::Weight],
    pub bias: &'a [T::Bias],
    pub stage: &'a T::Stage,
    pub winograd: Option<&'a Winograd>,
}

impl<T: ConvElement> Clone for ConvWeights<'_, T> {
    fn clone(&self) -> Self {
        *self
    }
}

impl<T: ConvElement> Copy for ConvWeights<'_, T> {}

/// Panel storage starting on a 64-byte boundary: the tiles load whole 64-byte panel rows, and a split
/// cache line costs the int8 tile about 10%. (A `Vec` keeps its buffer when moved; cloning re-aligns.)
#[derive(Debug)]
struct Panels<W> {
    buf: Vec<W>,
    start: usize,
    len: usize,
}

impl<W: Copy + Default> Panels<W> {
    fn new(values: &[W]) -> Panels<W> {
        let slack = 64 / std::mem::size_of::<W>();
        let mut buf = vec![W::default(); values.len() + slack];
        let start = buf.as_ptr().align_offset(64).min(slack);
        buf[start..start + values.len()].copy_from_slice(values);
        Panels {
            buf,
            start,
            len: values.len(),
        }
    }
}

impl<W: Copy + Default> Clone for Panels<W> {
    fn clone(&self) -> Self {
        Panels::new(self)
    }
}

impl<W> std::ops::Deref for Panels<W> {
    type Target = [W];
    fn deref(&self) -> &[W] {
        &self.buf[self.start..self.start + self.len]
    }
}

impl<W> std::ops::DerefMut for Panels<W> {
    fn deref_mut(&mut self) -> &mut [W] {
        &mut self.buf[self.start..self.start + self.len]
    }
}

/// Packs `weight` (PyTorch order `[cout, cin, kh, kw]`) into float `panels` (`packed_len` elements).
pub fn pack_into<W: Copy + Default>(
    shape: &ConvShape,
    weight: &[f32],
    panels: &mut [W],
    cast: impl Fn(f32) -> W,
) {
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
    panels.fill(W::default());
    for (o, filter) in weight.chunks_exact(cin * kh * kw).enumerate() {
        let (p, j) = (o / NR, o % NR);
        for (i, plane) in filter.chunks_exact(kh * kw).enumerate() {
            for (tap, &v) in plane.iter().enumerate() {
                panels[p * panel_len + (tap * cin + i) * NR + j] = cast(v);
            }
        }
    }
}

impl<T: FloatElement + ConvElement<Weight = T, Bias = f32, Stage = ()>> PackedConv<T> {
    /// `weight` in PyTorch order `[cout, cin, kh, kw]`; `bias` of `cout` values, or none for zero.
    pub fn pack(shape: ConvShape, weight: &[f32], bias: Option<&[f32]>) -> PackedConv<T> {
        let mut panels = vec![T::default(); packed_len(&shape)];
        pack_into(&shape, weight, &mut panels, |v| {
            T::encode(v, Quant::IDENTITY)
        });
        let mut padded_bias = vec![0f32; packed_bias_len(shape.cout)];
        if let Some(b) = bias {
            assert_eq!(b.len(), shape.cout);
            padded_bias[..shape.cout].copy_from_slice(b);
        }
        let winograd = Winograd::new::<T>(&shape, weight, &padded_bias[..shape.cout]).map(Box::new);
        PackedConv {
            shape,
            panels: Panels::new(&panels),
            bias: padded_bias,
            stage: (),
            winograd,
            out_q: Quant::IDENTITY,
        }
    }

    /// Multiplies weights and bias by `factor` (the reference's constant output scalings).
    pub fn scale_weights(&mut self, factor: f32) {
        for v in self.panels.iter_mut() {
            *v = T::encode(v.decode(Quant::IDENTITY) * factor, Quant::IDENTITY);
        }
        self.bias.iter_mut().for_each(|v| *v *= factor);
        if let Some(w) = &mut self.winograd {
            w.scale(factor);
        }
    }
}

impl PackedConv<u8> {
    /// An int8 convolution: weights `wq` (`[cout, cin, kh, kw]`, `cin` a multiple of 4) with real value
    /// `wq · w_scale[o]` per unit of input code (the input scales are folded in), bias in the same units,
    /// `input_zeros` per input channel, requantized to `out_q` (one quantization, or one per channel;
    /// `out_q` of the result is then the first channel's). Fails when a channel's requantization
    /// multiplier `w_scale[o] / out_q.scale` is not representable.
    pub fn pack_quantized(
        shape: ConvShape,
        wq: &[i8],
        w_scale: &[f32],
        bias_q: &[i32],
        input_zeros: &[i32],
        out_q: &[Quant],
    ) -> Result<PackedConv<u8>, String> {
        assert_eq!(shape.cin % 4, 0, "int8 convolutions need channels in fours");
        let panels_n = shape.cout.div_ceil(NR);
        let mut panels = vec![0i8; packed_len(&shape)];
        pack_int8_into(&shape, wq, &mut panels);
        let mut zero_sums = vec![0i32; panels_n * shape.taps() * NR];
        zero_sums_into(&shape, wq, input_zeros, &mut zero_sums);
        let mut bias = vec![0i32; packed_bias_len(shape.cout)];
        bias[..shape.cout].copy_from_slice(bias_q);
        let requant = (0..panels_n)
            .map(|p| requant_for(p, shape.cout, w_scale, out_q))
            .collect::<Result<_, _>>()?;
        Ok(PackedConv {
            shape,
            panels: Panels::new(&panels),
            bias,
            stage: Int8Stage {
                requant,
                zero_sums,
                winograd: QWinograd::new(&shape, wq, input_zeros).map(Box::new),
            },
            winograd: None,
            out_q: out_q[0],
        })
    }

    /// Multiplies the real output by a power of two (the mask head's 0.25): an exact shift change.
    /// Fails, leaving the shifts unusable, when a shift leaves `1..=62`.
    pub fn scale_output_pow2(&mut self, factor: f32) -> Result<(), String> {
        let exponent = factor.log2();
        assert!(
            exponent.fract() == 0.0,
            "int8 output scaling must be a power of two"
        );
        for r in &mut self.stage.requant {
            for (shift, m) in r.shift.iter_mut().zip(&r.multiplier) {
                if *m != 0 {
                    *shift -= exponent as i32;
                    if !(1..=62).contains(shift) {
                        return Err(format!(
                            "requantization shift {shift} outside 1..=62 after scaling by {factor}"
                        ));
                    }
                }
            }
        }
        Ok(())
    }
}

/// The output stage of panel `p`: channel `o` is requantized by `w_scale[o] / out_q[o].scale` (`out_q`:
/// one quantization for all channels, or one per channel).
pub fn requant_for(
    p: usize,
    cout: usize,
    w_scale: &[f32],
    out_q: &[Quant],
) -> Result<Requant, String> {
    let mut r = NO_REQUANT;
    for j in 0..NR.min(cout.saturating_sub(p * NR)) {
        let o = p * NR + j;
        let q = out_q[if out_q.len() == 1 { 0 } else { o }];
        let real = w_scale[o] as f64 / q.scale as f64;
        (r.multiplier[j], r.shift[j]) = checked_multiplier(real).map_err(|e| {
            format!(
                "output channel {o} (weight scale {}, output scale {}): {e}",
                w_scale[o], q.scale
            )
        })?;
        r.zero[j] = q.zero;
    }
    Ok(r)
}

impl<T: ConvElement> PackedConv<T> {
    /// One convolution computing `a`'s outputs followed by `b`'s (same input, same geometry, same output
    /// quantization), so that two branches reading one tensor run as one wider matrix product.
    pub fn concat_outputs(a: &PackedConv<T>, b: &PackedConv<T>) -> PackedConv<T> {
        let s = a.shape;
        assert!(
            s.cout.is_multiple_of(NR)
                && ConvShape {
                    cout: b.shape.cout,
                    ..s
                } == b.shape
                && a.out_q == b.out_q,
            "outputs cannot be concatenated"
        );
        PackedConv {
            shape: ConvShape {
                cout: s.cout + b.shape.cout,
                ..s
            },
            panels: Panels::new(&[&*a.panels, &*b.panels].concat()),
            bias: [a.bias.as_slice(), &b.bias].concat(),
            stage: a.stage.concat(&b.stage),
            winograd: match (&a.winograd, &b.winograd) {
                (Some(x), Some(y)) => Winograd::concat(x, y).map(Box::new),
                _ => None,
            },
            out_q: a.out_q,
        }
    }

    pub fn weights(&self) -> ConvWeights<'_, T> {
        ConvWeights {
            shape: self.shape,
            panels: &self.panels,
            bias: &self.bias,
            stage: &self.stage,
            winograd: self.winograd.as_deref(),
        }
    }

    /// The layout of this convolution's output for an input of `h × w`: dense, with its quantization.
    pub fn output_layout(&self, h: usize, w: usize) -> Layout {
        let (oh, ow) = self.shape.output_size(h, w);
        Layout::dense(oh, ow, self.shape.cout).with_q(self.out_q)
    }
}

impl<T: ConvElement> ConvWeights<'_, T> {
    fn panel(&self, p: usize) -> (&[T::Weight], &[T::Bias]) {
        let len = self.shape.taps() * self.shape.cin * NR;
        (
            &self.panels[p * len..(p + 1) * len],
            &self.bias[p * NR..(p + 1) * NR],
        )
    }
}

macro_rules! float_conv_element {
    ($t:ty) => {
        impl ConvElement for $t {
            type Weight = $t;
            type Bias = f32;
            type Stage = ();
            const CHANNEL_MULTIPLE: usize = 1;
            // f16 partial sums would be rounded to half between blocks.
            const BLOCKED: bool = std::mem::size_of::<$t>() == 4;
            fn rows_per_tile(isa: Isa) -> usize {
                rows_per_tile(isa)
            }
            type Scratch = f32;
            fn runs_transformed(conv: &ConvWeights<Self>, isa: Isa) -> bool {
                conv.winograd.is_some() && isa != Isa::Scalar
            }
            fn run_transformed(
                isa: IsaToken,
                conv: ConvWeights<Self>,
                input: &[Self],
                il: Layout,
                out: &mut [Self],
                ol: Layout,
                rows: Range<usize>,
                relu: bool,
                scratch: &mut [f32],
            ) {
                let w = conv.winograd.expect("a transformed form");
                winograd_conv2d(isa, w, input, il, out, ol, rows, relu, scratch)
            }
            type Prepared = ();
            fn prepare(_: &ConvWeights<Self>, _: usize, _: &[Tap], _: bool) {}
            fn tile(isa: IsaToken, conv: &ConvWeights<Self>, p: usize, _: &(), t: TileSpan<Self>) {
                let (panel, bias) = conv.panel(p);
                Tile {
                    input: t.input,
                    taps: t.taps,
                    panel,
                    bias,
                    out: t.out,
                    rows: t.rows,
                    accumulate: t.accumulate,
                    relu: t.relu,
                }
                .run(isa)
            }
        }
    };
}
float_conv_element!(f32);
float_conv_element!(f16);

impl ConvElement for u8 {
    type Weight = i8;
    type Bias = i32;
    type Stage = Int8Stage;
    const CHANNEL_MULTIPLE: usize = 4;
    const BLOCKED: bool = false;
    fn rows_per_tile(isa: Isa) -> usize {
        q_rows_per_tile(isa)
    }
    type Scratch = i32;
    /// AVX2 only: VNNI's direct tile makes four products per `vpdpbusd` lane, more than the
    /// transform saves (see `qwinograd`), and AVX-512 without VNNI has not been measured.
    fn runs_transformed(conv: &ConvWeights<Self>, isa: Isa) -> bool {
        conv.stage.winograd.is_some() && isa == Isa::Avx2
    }
    fn run_transformed(
        isa: IsaToken,
        conv: ConvWeights<Self>,
        input: &[u8],
        il: Layout,
        out: &mut [u8],
        ol: Layout,
        rows: Range<usize>,
        relu: bool,
        scratch: &mut [i32],
    ) {
        let q = QConv {
            w: conv.stage.winograd().expect("a transformed form"),
            bias: conv.bias,
            requant: &conv.stage.requant,
        };
        qwinograd_conv2d(isa, q, input, il, out, ol, rows, relu, scratch)
    }
    type Prepared = ([i32; NR], Requant);

    /// The bias is corrected by the zero-point sums of exactly the taps the tiles read, so padding
    /// (skipped taps) contributes real zero.
    fn prepare(conv: &ConvWeights<Self>, p: usize, taps: &[Tap], relu: bool) -> Self::Prepared {
        let s = &conv.shape;
        let (_, bias) = conv.panel(p);
        let mut corrected = [0i32; NR];
        corrected.copy_from_slice(bias);
        let sums = &conv.stage.zero_sums[p * s.taps() * NR..(p + 1) * s.taps() * NR];
        for tap in taps {
            let first = tap.b / (s.cin * NR);
            for k in first..first + tap.k / s.cin {
                for (c, z) in corrected.iter_mut().zip(&sums[k * NR..(k + 1) * NR]) {
                    *c -= z;
                }
            }
        }
        let requant = Requant {
            relu,
            ..conv.stage.requant[p]
        };
        (corrected, requant)
    }

    fn tile(
        isa: IsaToken,
        conv: &ConvWeights<Self>,
        p: usize,
        prepared: &Self::Prepared,
        t: TileSpan<Self>,
    ) {
        let (panel, _) = conv.panel(p);
        let (corrected, requant) = prepared;
        QTile {
            input: t.input,
            taps: t.taps,
            panel,
            bias: corrected,
            requant,
            out: t.out,
            rows: t.rows,
        }
        .run(isa)
    }
}

/// `out = act(conv(input))` with output channels written into `out_layout`'s channel range.
pub fn conv2d<T: ConvElement>(
    isa: IsaToken,
    conv: ConvWeights<T>,
    input: &[T],
    il: Layout,
    out: &mut [T],
    ol: Layout,
    relu: bool,
) {
    conv2d_rows(isa, conv, input, il, out, ol, 0..ol.h, relu);
}

/// `conv2d` for the output rows `rows` of view `ol` only, written to `out` from its start (output row
/// `rows.start` first): a convolution run a band of rows at a time, each output exactly as `conv2d`
/// computes it.
#[allow(clippy::too_many_arguments)]
pub fn conv2d_rows<T: ConvElement>(
    isa: IsaToken,
    conv: ConvWeights<T>,
    input: &[T],
    il: Layout,
    out: &mut [T],
    ol: Layout,
    rows: Range<usize>,
    relu: bool,
) {
    let s = conv.shape;
    assert_eq!(il.c, s.cin, "input channels");
    assert_eq!(s.cin % T::CHANNEL_MULTIPLE, 0, "input channels");
    assert_eq!(ol.c, s.cout, "output channels");
    assert_eq!((ol.h, ol.w), s.output_size(il.h, il.w), "output size");
    assert!(rows.start <= rows.end && rows.end <= ol.h, "output rows");
    let row_len = ol.w * ol.stride;
    let band = rows.len() * row_len;
    assert!(
        input.len() >= il.span() && out.len() >= band,
        "buffer lengths"
    );
    out[..band]
        .par_chunks_mut(row_len)
        .zip(rows.clone())
        .for_each(|(row, oy)| {
            conv_row(isa, conv, input, il, row, ol, oy, relu);
        });
    edge_columns(isa, conv, input, il, &mut out[..band], ol, rows, relu);
}

/// The kernel rows of output row `oy` that land inside an input of height `in_h`.
fn valid_kernel_rows(s: &ConvShape, in_h: usize, oy: usize) -> Range<usize> {
    let top = (oy * s.stride) as isize - s.pad_h as isize;
    let start = (-top).max(0) as usize;
    let end = ((in_h as isize - top).max(0) as usize).min(s.kh);
    start..end.max(start)
}

/// The columns outside `interior_columns` of output rows `rows` (`band` holds them, the first row
/// first). Their taps differ from column to column, so they are tiled down a column instead: output
/// rows with the same valid kernel rows read the same taps one input row further each, and make one
/// tile of up to the ISA's rows, where a tile per pixel would use one of its rows.
#[allow(clippy::too_many_arguments)]
fn edge_columns<T: ConvElement>(
    isa: IsaToken,
    conv: ConvWeights<T>,
    input: &[T],
    il: Layout,
    band: &mut [T],
    ol: Layout,
    rows: Range<usize>,
    relu: bool,
) {
    let s = &conv.shape;
    let (lo, hi) = interior_columns(s, il.w, ol.w);
    if lo == 0 && hi == ol.w {
        return;
    }
    let mr = T::rows_per_tile(isa.isa()).min(rows.len()).max(1);
    let row_len = ol.w * ol.stride;
    let a_step = s.stride * il.w * il.stride;
    band.par_chunks_mut(mr * row_len)
        .enumerate()
        .for_each(|(c, chunk)| {
            let first = rows.start + c * mr;
            let last = (first + mr).min(rows.end);
            let mut oy = first;
            while oy < last {
                let valid = valid_kernel_rows(s, il.h, oy);
                let run = (oy..last)
                    .take_while(|&y| valid_kernel_rows(s, il.h, y) == valid)
                    .count();
                for ox in (0..lo).chain(hi..ol.w) {
                    let taps = taps_for(s, il, oy, ox);
                    for p in 0..s.cout.div_ceil(NR) {
                        let prep = T::prepare(&conv, p, &taps, relu);
                        let span = TileSpan {
                            input,
                            taps: &taps,
                            out: &mut *chunk,
                            rows: TileRows {
                                a_base: (ox * s.stride * il.stride) as isize,
                                a_step,
                                out_base: (oy - first) * row_len
                                    + ox * ol.stride
                                    + ol.offset
                                    + p * NR,
                                out_step: row_len,
                                m: run,
                                n: (s.cout - p * NR).min(NR),
                            },
                            accumulate: false,
                            relu,
                        };
                        T::tile(isa, &conv, p, &prep, span);
                    }
                }
                oy += run;
            }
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
    for ky in valid_kernel_rows(s, il.h, oy) {
        let iy = oy * s.stride + ky - s.pad_h;
        let row = (iy * il.w * il.stride + il.offset) as isize;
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

/// The interior columns of output row `oy` (`conv2d_rows` tiles the edge columns down the columns;
/// the Winograd products, 1×1, have no edge columns).
#[allow(clippy::too_many_arguments)]
pub(super) fn conv_row<T: ConvElement>(
    isa: IsaToken,
    conv: ConvWeights<T>,
    input: &[T],
    il: Layout,
    row: &mut [T],
    ol: Layout,
    oy: usize,
    relu: bool,
) {
    let s = &conv.shape;
    let (lo, hi) = interior_columns(s, il.w, ol.w);
    let kc = if T::BLOCKED { KC } else { usize::MAX };
    let (pieces, ends) = blocked(&taps_for(s, il, oy, lo.min(ol.w.saturating_sub(1))), kc);
    let a_step = s.stride * il.stride;
    for p in 0..s.cout.div_ceil(NR) {
        let n = (s.cout - p * NR).min(NR);
        let mut tile = |ox: usize,
                        m: usize,
                        taps: &[Tap],
                        prep: &T::Prepared,
                        accumulate: bool,
                        relu: bool| {
            let span = TileSpan {
                input,
                taps,
                out: &mut *row,
                rows: TileRows {
                    a_base: (ox * a_step) as isize,
                    a_step,
                    out_base: ox * ol.stride + ol.offset + p * NR,
                    out_step: ol.stride,
                    m,
                    n,
                },
                accumulate,
                relu,
            };
            T::tile(isa, &conv, p, prep, span)
        };
        let mut start = 0;
        for (b, &end) in ends.iter().enumerate() {
            let block = &pieces[start..end];
            let block_relu = relu && end == pieces.len();
            let prep = T::prepare(&conv, p, block, block_relu);
            if lo < hi {
                tile(lo, hi - lo, block, &prep, b > 0, block_relu);
            }
            start = end;
        }
    }
}

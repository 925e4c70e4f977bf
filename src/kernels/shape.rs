//! The bottom layer of the kernels: the geometry every kernel shares (convolution shapes, weight
//! panels, reduction taps) and the bounds check the register tiles make before their unchecked SIMD
//! code. It depends on nothing else in the crate.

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

/// Output channels per packed weight panel (two AVX-512 registers).
pub const NR: usize = 32;

/// One contiguous run of the reduction: `k` input values starting `a` elements after the pixel's
/// origin, multiplied by `k` panel rows starting at panel element `b`.
#[derive(Clone, Copy, Debug, Default)]
pub struct Tap {
    pub a: isize,
    pub b: usize,
    pub k: usize,
}

/// Elements of the panels for `shape` (bias excluded).
pub const fn packed_len(shape: &ConvShape) -> usize {
    shape.cout.div_ceil(NR) * shape.taps() * shape.cin * NR
}

/// Elements of the zero-padded bias for `cout` channels.
pub const fn packed_bias_len(cout: usize) -> usize {
    cout.div_ceil(NR) * NR
}

/// Which pixels a register tile computes and where they lie: pixel `i < m` reads its taps from
/// input element `a_base + tap.a + i·a_step` on and writes output channels `..n` from element
/// `out_base + i·out_step` on. The float and int8 tiles and the convolution's row driver share it.
#[derive(Clone, Copy, Debug)]
pub struct TileRows {
    pub a_base: isize,
    pub a_step: usize,
    pub out_base: usize,
    pub out_step: usize,
    pub m: usize,
    pub n: usize,
}

impl TileRows {
    /// The rows as consecutive register tiles of at most `mr` pixels each.
    pub fn register_tiles(self, mr: usize) -> impl Iterator<Item = TileRows> {
        (0..self.m).step_by(mr).map(move |first| TileRows {
            a_base: self.a_base + (first * self.a_step) as isize,
            out_base: self.out_base + first * self.out_step,
            m: (self.m - first).min(mr),
            ..self
        })
    }
}

/// The lengths of a tile's slices.
pub struct Reach {
    pub input: usize,
    pub panel: usize,
    pub bias: usize,
    pub out: usize,
}

impl Reach {
    pub fn of<A, P, B, O>(input: &[A], panel: &[P], bias: &[B], out: &[O]) -> Reach {
        Reach {
            input: input.len(),
            panel: panel.len(),
            bias: bias.len(),
            out: out.len(),
        }
    }
}

/// Asserts that a tile of `m ≥ 1` pixels (a run of any length) × `n ≤ NR` channels, reading `taps` from pixel rows
/// `a_base + i·a_step` and writing rows `out_base + i·out_step`, stays inside slices of lengths `reach`:
/// the bound the float and int8 tiles check before their unchecked SIMD code.
pub fn check_reach(reach: Reach, taps: &[Tap], rows: &TileRows) {
    let TileRows {
        a_base,
        a_step,
        out_base,
        out_step,
        m,
        n,
    } = *rows;
    assert!(
        m >= 1 && (1..=NR).contains(&n),
        "tile of {m}x{n}: needs at least one pixel and 1 to {NR} channels"
    );
    assert!(reach.bias >= NR, "bias needs {NR} values");
    for tap in taps {
        let first = a_base + tap.a;
        assert!(first >= 0, "tap reads before the input");
        let end = first as usize + (m - 1) * a_step + tap.k;
        assert!(end <= reach.input, "tap reads past the input");
        assert!(
            tap.b + tap.k * NR <= reach.panel,
            "tap reads past the weight panel"
        );
    }
    assert!(
        out_base + (m - 1) * out_step + n <= reach.out,
        "tile writes past the output"
    );
}

/// Lane mask of the `n` valid channels among the 16 of vector `v`.
#[cfg(target_arch = "x86_64")]
pub fn lanes(n: usize, v: usize) -> std::arch::x86_64::__mmask16 {
    let valid = n.saturating_sub(16 * v).min(16);
    ((1u32 << valid) - 1) as std::arch::x86_64::__mmask16
}

/// Splits taps into pieces of at most `kc` and groups consecutive pieces into blocks of at most `kc`.
/// Returns the pieces and the end index of each block (at least one block).
pub fn blocked(taps: &[Tap], kc: usize) -> (ArrayVec<[Tap; 128]>, ArrayVec<[usize; 64]>) {
    let mut pieces = ArrayVec::new();
    let mut ends = ArrayVec::new();
    let mut in_block = 0;
    for tap in taps {
        let mut done = 0;
        while done < tap.k {
            if in_block == kc {
                ends.push(pieces.len());
                in_block = 0;
            }
            let k = (tap.k - done).min(kc - in_block);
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

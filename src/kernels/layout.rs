//! Where a channels-last tensor (batch 1, rows × columns × channels) sits inside a flat slice, and how its
//! stored values map to reals.

use super::element::Quant;

/// A view's geometry: `h × w` pixels of `c` channels, pixel `(y, x)` channel `k` at
/// `(y * w + x) * stride + offset + k`. `stride > c` lets several tensors share one buffer as channel
/// ranges, which is how the network's concatenations cost nothing. `q` is the quantization of the
/// channel range (int8 tensors; identity for floats): channel ranges of one buffer may differ.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Layout {
    pub h: usize,
    pub w: usize,
    pub c: usize,
    pub stride: usize,
    pub offset: usize,
    pub q: Quant,
}

impl Layout {
    pub const fn dense(h: usize, w: usize, c: usize) -> Layout {
        Layout {
            h,
            w,
            c,
            stride: c,
            offset: 0,
            q: Quant::IDENTITY,
        }
    }

    pub const fn with_q(self, q: Quant) -> Layout {
        Layout { q, ..self }
    }

    /// The first `h` rows of this view: a band of rows, as a kernel run a band at a time sees it.
    pub const fn with_rows(self, h: usize) -> Layout {
        Layout { h, ..self }
    }

    /// Channels `start .. start + count` of this view.
    pub fn channels(self, start: usize, count: usize) -> Layout {
        assert!(
            start + count <= self.c,
            "channel range {start}+{count} outside {} channels",
            self.c
        );
        Layout {
            c: count,
            offset: self.offset + start,
            ..self
        }
    }

    pub const fn pixels(&self) -> usize {
        self.h * self.w
    }

    /// Elements a slice must hold for this view.
    pub const fn span(&self) -> usize {
        self.h * self.w * self.stride
    }

    pub const fn at(&self, y: usize, x: usize) -> usize {
        (y * self.w + x) * self.stride + self.offset
    }

    pub const fn is_dense(&self) -> bool {
        self.stride == self.c && self.offset == 0
    }
}

//! Replicate padding to a multiple of 8 (the reference's `InputPadder`), and input normalisation.

use crate::kernels::{Element, Layout};
use crate::yuv::{rgb_at, Coefficients};
use crate::Image;
use rayon::prelude::*;

/// Where the padding rows go; the columns are always split with the extra one on the right.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum PadMode {
    /// Rows split between top and bottom, the extra one at the bottom (Sintel evaluation).
    #[default]
    Sintel,
    /// All padding rows at the bottom (KITTI evaluation).
    Kitti,
}

impl PadMode {
    pub fn parse(name: &str) -> Option<PadMode> {
        match name.to_ascii_lowercase().as_str() {
            "sintel" => Some(PadMode::Sintel),
            "kitti" => Some(PadMode::Kitti),
            _ => None,
        }
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Padding {
    pub top: usize,
    pub left: usize,
    /// Padded size, a multiple of 8 on both axes.
    pub height: usize,
    pub width: usize,
}

impl Padding {
    pub fn new(height: usize, width: usize, mode: PadMode) -> Padding {
        let (pad_h, pad_w) = (
            height.next_multiple_of(8) - height,
            width.next_multiple_of(8) - width,
        );
        let top = match mode {
            PadMode::Sintel => pad_h / 2,
            PadMode::Kitti => 0,
        };
        Padding {
            top,
            left: pad_w / 2,
            height: height + pad_h,
            width: width + pad_w,
        }
    }
}

/// Writes `2·(v/255) − 1` of the RGB values of `image` (YUV frames converted with `k`), replicate-padded
/// by `pad`, into the dense `pad.height × pad.width` view `l` (3 channels, or 4 with a zero fourth where
/// int8 needs it).
pub fn normalise_padded<T: Element>(
    image: &Image,
    k: &Coefficients,
    pad: Padding,
    out: &mut [T],
    l: Layout,
) {
    assert!(l.is_dense() && (l.h, l.w) == (pad.height, pad.width) && l.c >= 3);
    let zero = T::encode(0.0, l.q);
    out[..l.span()]
        .par_chunks_mut(pad.width * l.c)
        .enumerate()
        .for_each(|(y, row)| {
            let sy = y.saturating_sub(pad.top).min(image.height - 1);
            for (x, px) in row.chunks_exact_mut(l.c).enumerate() {
                let sx = x.saturating_sub(pad.left).min(image.width - 1);
                for (v, c) in px.iter_mut().zip(rgb_at(image, k, sx, sy)) {
                    *v = T::encode(2.0 * (c as f32 / 255.0) - 1.0, l.q);
                }
                px[3..].fill(zero);
            }
        });
}

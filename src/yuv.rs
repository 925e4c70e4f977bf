//! Camera-native input: the YUV pixel formats (NV12, NV21, I420, YUYV, UYVY), their planes, and the
//! conversion to the 8-bit RGB that the network's input normalisation reads.
//!
//! The conversion is exact integer arithmetic, so it is the same on every CPU and testable with
//! hand-derived vectors. For a pixel with luma `Y` and chroma `U` (Cb), `V` (Cr):
//!
//! ```text
//! R = clamp((cy·(Y − y0) + rv·(V − 128)              + 2^15) >> 16, 0, 255)
//! G = clamp((cy·(Y − y0) + gu·(U − 128) + gv·(V − 128) + 2^15) >> 16, 0, 255)
//! B = clamp((cy·(Y − y0) + bu·(U − 128)              + 2^15) >> 16, 0, 255)
//! ```
//!
//! `>>` is an arithmetic shift (floor), so `+ 2^15` rounds half up. `y0` is 16 for limited range and 0
//! for full range; the coefficients are the matrix's real values times 2^16, rounded (see
//! [`Coefficients::of`]). Luma below 16 in limited range is not clamped before the matrix (it is the
//! standard's footroom; OpenCV's `cvtColor` clamps it to 16 first).
//!
//! Chroma is upsampled by nearest neighbour, like OpenCV's `cvtColor`: pixel `(x, y)` takes the chroma
//! sample `(x / 2, y / 2)` in the 4:2:0 formats (NV12, NV21, I420) and `(x / 2, y)` in the 4:2:2 ones
//! (YUYV, UYVY): every 2×2 (or 2×1) block of pixels shares one chroma pair, whatever the siting the
//! camera used.

use crate::error::invalid;
use crate::{Image, PixelFormat, Result};

/// The YCbCr matrix a camera or decoder encoded its frames with.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum YuvMatrix {
    /// ITU-R BT.601 (SD video, most USB and automotive cameras, OpenCV's `cvtColor`). The default.
    #[default]
    Bt601,
    /// ITU-R BT.709 (HD video).
    Bt709,
}

/// The code range of Y, U and V.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum YuvRange {
    /// "Video" or "TV" range: Y in 16..=235, U and V in 16..=240. The default.
    #[default]
    Limited,
    /// "Full" or "PC" range (JPEG): all of 0..=255.
    Full,
}

/// How the YUV frames of a session are encoded (ignored for RGB and grey frames).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub struct YuvEncoding {
    pub matrix: YuvMatrix,
    pub range: YuvRange,
}

/// One plane of a frame: rows `stride` bytes apart.
#[derive(Clone, Copy, Debug, Default)]
pub struct Plane<'a> {
    pub data: &'a [u8],
    pub stride: usize,
}

/// The fixed-point matrix of one [`YuvEncoding`] (the module comment has the formula).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Coefficients {
    pub y0: i32,
    pub cy: i32,
    pub rv: i32,
    pub gu: i32,
    pub gv: i32,
    pub bu: i32,
}

impl Coefficients {
    /// `round(2^16 · c)` of the real coefficients: with `Kr`, `Kb` of the matrix (BT.601: 0.299, 0.114;
    /// BT.709: 0.2126, 0.0722), `Kg = 1 − Kr − Kb`, `cy = 1`, `rv = 2(1 − Kr)`, `bu = 2(1 − Kb)`,
    /// `gu = −2Kb(1 − Kb)/Kg`, `gv = −2Kr(1 − Kr)/Kg`; limited range scales `cy` by 255/219 and the
    /// chroma coefficients by 255/224. `tests/yuv.rs` re-derives these integers from that formula.
    pub const fn of(encoding: YuvEncoding) -> Coefficients {
        let (y0, cy, [rv, gu, gv, bu]) = match (encoding.matrix, encoding.range) {
            (YuvMatrix::Bt601, YuvRange::Limited) => (16, 76309, [104597, -25675, -53279, 132201]),
            (YuvMatrix::Bt601, YuvRange::Full) => (0, 65536, [91881, -22553, -46802, 116130]),
            (YuvMatrix::Bt709, YuvRange::Limited) => (16, 76309, [117489, -13975, -34925, 138438]),
            (YuvMatrix::Bt709, YuvRange::Full) => (0, 65536, [103206, -12276, -30679, 121609]),
        };
        Coefficients {
            y0,
            cy,
            rv,
            gu,
            gv,
            bu,
        }
    }

    /// The RGB of one pixel.
    #[inline]
    pub fn rgb(&self, y: u8, u: u8, v: u8) -> [u8; 3] {
        let luma = self.cy * (y as i32 - self.y0) + (1 << 15);
        let (u, v) = (u as i32 - 128, v as i32 - 128);
        let channel = |sum: i32| (sum >> 16).clamp(0, 255) as u8;
        [
            channel(luma + self.rv * v),
            channel(luma + self.gu * u + self.gv * v),
            channel(luma + self.bu * u),
        ]
    }
}

/// Bytes per row and rows of each plane of a `width × height` frame (`None` for absent planes).
pub(crate) fn plane_shapes(
    format: PixelFormat,
    width: usize,
    height: usize,
) -> [Option<(usize, usize)>; 3] {
    let (w2, h2) = (width / 2, height / 2);
    match format {
        PixelFormat::Nv12 | PixelFormat::Nv21 => [Some((width, height)), Some((2 * w2, h2)), None],
        PixelFormat::I420 => [Some((width, height)), Some((w2, h2)), Some((w2, h2))],
        _ => [Some((width * format.bytes_per_pixel(), height)), None, None],
    }
}

/// Why a `width × height` frame cannot be held in `format`, if it cannot.
pub(crate) fn check_size(format: PixelFormat, width: usize, height: usize) -> Result<()> {
    let (even_width, even_height) = match format {
        PixelFormat::Nv12 | PixelFormat::Nv21 | PixelFormat::I420 => (true, true),
        PixelFormat::Yuyv | PixelFormat::Uyvy => (true, false),
        _ => (false, false),
    };
    if (even_width && !width.is_multiple_of(2)) || (even_height && !height.is_multiple_of(2)) {
        let what = if even_height {
            "width and height"
        } else {
            "width"
        };
        return Err(invalid(format!(
            "a {format:?} frame needs an even {what} (its chroma is subsampled), this one is {width}x{height}"
        )));
    }
    Ok(())
}

/// The chroma planes of a frame stored in one buffer, planes back to back: NV12/NV21 chroma rows
/// `stride` bytes apart after the `height` luma rows; I420's U plane after them with rows `stride / 2`
/// apart, then its V plane (V4L2's single-planar layout, OpenCV's `(height·3/2) × width` Mat).
pub(crate) fn contiguous_chroma<'a>(
    format: PixelFormat,
    data: &'a [u8],
    height: usize,
    stride: usize,
) -> Result<[Plane<'a>; 2]> {
    let chroma_stride = match format {
        PixelFormat::Nv12 | PixelFormat::Nv21 => stride,
        PixelFormat::I420 if stride.is_multiple_of(2) => stride / 2,
        PixelFormat::I420 => {
            return Err(invalid(format!(
                "an I420 frame in one buffer needs an even stride (its chroma rows are stride / 2 apart), this one is {stride}"
            )))
        }
        _ => return Ok([Plane::default(); 2]),
    };
    let rest = |offset: usize| data.get(offset..).unwrap_or_default();
    let first = height * stride;
    let second = first + height / 2 * chroma_stride;
    Ok([
        Plane {
            data: rest(first),
            stride: chroma_stride,
        },
        Plane {
            data: if format == PixelFormat::I420 {
                rest(second)
            } else {
                &[]
            },
            stride: if format == PixelFormat::I420 {
                chroma_stride
            } else {
                0
            },
        },
    ])
}

/// Checks that every plane of `image` holds its rows.
pub(crate) fn validate_planes(image: &Image) -> Result<()> {
    check_size(image.format, image.width, image.height)?;
    let planes = [
        Plane {
            data: image.data,
            stride: image.stride,
        },
        image.chroma[0],
        image.chroma[1],
    ];
    let names = match image.format {
        PixelFormat::Nv12 | PixelFormat::Nv21 => ["Y plane", "UV plane", ""],
        PixelFormat::I420 => ["Y plane", "U plane", "V plane"],
        _ => ["image", "", ""],
    };
    let shapes = plane_shapes(image.format, image.width, image.height);
    for ((plane, name), shape) in planes.iter().zip(names).zip(shapes) {
        let Some((row, rows)) = shape else { continue };
        if plane.stride < row {
            return Err(invalid(format!(
                "{name} stride {} is less than a row of {} {:?} pixels ({row} bytes)",
                plane.stride, image.width, image.format
            )));
        }
        let needed = (rows - 1) * plane.stride + row;
        if plane.data.len() < needed {
            return Err(invalid(format!(
                "{name} holds {} bytes, {rows} rows of {row} bytes with stride {} need {needed} ({}x{} {:?} frame)",
                plane.data.len(),
                plane.stride,
                image.width,
                image.height,
                image.format
            )));
        }
    }
    Ok(())
}

/// The RGB of pixel `(x, y)` of a validated image.
#[inline]
pub(crate) fn rgb_at(image: &Image, k: &Coefficients, x: usize, y: usize) -> [u8; 3] {
    let row = &image.data[y * image.stride..];
    let chroma =
        |plane: usize, cx: usize| image.chroma[plane].data[y / 2 * image.chroma[plane].stride + cx];
    match image.format {
        PixelFormat::Rgb8 => [row[3 * x], row[3 * x + 1], row[3 * x + 2]],
        PixelFormat::Bgr8 => [row[3 * x + 2], row[3 * x + 1], row[3 * x]],
        PixelFormat::Rgba8 => [row[4 * x], row[4 * x + 1], row[4 * x + 2]],
        PixelFormat::Bgra8 => [row[4 * x + 2], row[4 * x + 1], row[4 * x]],
        PixelFormat::Gray8 => [row[x]; 3],
        PixelFormat::Nv12 => k.rgb(row[x], chroma(0, x & !1), chroma(0, x | 1)),
        PixelFormat::Nv21 => k.rgb(row[x], chroma(0, x | 1), chroma(0, x & !1)),
        PixelFormat::I420 => k.rgb(row[x], chroma(0, x / 2), chroma(1, x / 2)),
        PixelFormat::Yuyv => {
            let pair = &row[4 * (x / 2)..];
            k.rgb(pair[2 * (x % 2)], pair[1], pair[3])
        }
        PixelFormat::Uyvy => {
            let pair = &row[4 * (x / 2)..];
            k.rgb(pair[1 + 2 * (x % 2)], pair[0], pair[2])
        }
    }
}

impl Image<'_> {
    /// The 8-bit RGB the engine reads at pixel `(x, y)` (YUV frames converted with `encoding`):
    /// what the network's input is made from. Panics if `(x, y)` is outside the frame.
    pub fn rgb(&self, x: usize, y: usize, encoding: YuvEncoding) -> [u8; 3] {
        assert!(
            x < self.width && y < self.height,
            "pixel ({x}, {y}) is outside the {}x{} frame",
            self.width,
            self.height
        );
        rgb_at(self, &Coefficients::of(encoding), x, y)
    }
}

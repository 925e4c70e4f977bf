//! KITTI flow PNGs: 16-bit RGB, red and green `u·64 + 2^15` and `v·64 + 2^15`, blue 1 where the flow is
//! valid. Invalid pixels are stored as three zero words (as the KITTI development kit writes them) and read
//! back as (0, 0).

use super::FlowMap;
use crate::error::Result;
use image::{DynamicImage, ImageBuffer, ImageFormat, Rgb};
use std::path::Path;

const OFFSET: f32 = 32768.0;
const SCALE: f32 = 64.0;

/// One flow component as a 16-bit word: rounded to the nearest 1/64 px, clamped to the representable
/// range [−512, 512 − 1/64]. (Rounding before the offset is added keeps the sub-step bits: the
/// product by 64 is exact, the sum near 2^15 is not.)
fn word(component: f32) -> u16 {
    ((component * SCALE).round() + OFFSET).clamp(0.0, 65535.0) as u16
}

/// PNG bytes of `flow`; a pixel is written valid when its flag is set and both components are finite.
pub fn encode(flow: &FlowMap) -> std::result::Result<Vec<u8>, String> {
    let (w, h) = (flow.width, flow.height);
    if flow.uv.len() != 2 * w * h || flow.valid.len() != w * h {
        return Err(format!(
            "a {w}x{h} flow needs {} values and {} flags",
            2 * w * h,
            w * h
        ));
    }
    let mut words = Vec::with_capacity(3 * w * h);
    for (uv, &valid) in flow.uv.chunks_exact(2).zip(&flow.valid) {
        if valid && uv[0].is_finite() && uv[1].is_finite() {
            words.extend_from_slice(&[word(uv[0]), word(uv[1]), 1]);
        } else {
            words.extend_from_slice(&[0, 0, 0]);
        }
    }
    let size = |n: usize| u32::try_from(n).map_err(|_| format!("{w}x{h} is too large for a PNG"));
    let picture: ImageBuffer<Rgb<u16>, Vec<u16>> = ImageBuffer::from_raw(size(w)?, size(h)?, words)
        .ok_or_else(|| "internal: buffer size".to_string())?;
    let mut bytes = std::io::Cursor::new(Vec::new());
    DynamicImage::ImageRgb16(picture)
        .write_to(&mut bytes, ImageFormat::Png)
        .map_err(|e| format!("cannot encode the PNG: {e}"))?;
    Ok(bytes.into_inner())
}

/// Decodes a KITTI flow PNG; anything but a 16-bit RGB PNG is an error.
pub fn decode(bytes: &[u8]) -> std::result::Result<FlowMap, String> {
    let picture = image::load_from_memory_with_format(bytes, ImageFormat::Png)
        .map_err(|e| format!("not a readable PNG: {e}"))?;
    let DynamicImage::ImageRgb16(picture) = picture else {
        return Err(format!(
            "not a KITTI flow PNG: {:?} pixels, expected 16-bit RGB",
            picture.color()
        ));
    };
    let (width, height) = (picture.width() as usize, picture.height() as usize);
    let mut uv = Vec::with_capacity(2 * width * height);
    let mut valid = Vec::with_capacity(width * height);
    for pixel in picture.pixels() {
        let [u, v, flag] = pixel.0;
        let is_valid = flag != 0;
        let decode = |w: u16| (f32::from(w) - OFFSET) / SCALE;
        uv.extend_from_slice(&if is_valid {
            [decode(u), decode(v)]
        } else {
            [0.0, 0.0]
        });
        valid.push(is_valid);
    }
    Ok(FlowMap {
        width,
        height,
        uv,
        valid,
    })
}

pub fn read(path: &Path) -> Result<FlowMap> {
    decode(&super::read_bytes(path)?).map_err(super::named(path))
}

pub fn write(path: &Path, flow: &FlowMap) -> Result<()> {
    super::write_bytes(path, &encode(flow).map_err(super::named(path))?)
}

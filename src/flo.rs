//! Middlebury `.flo` files: magic 202021.25, width, height (little-endian i32), then interleaved (u, v)
//! float32 rows.

use crate::error::{Error, Result};
use std::io::{Read, Write};

const MAGIC: f32 = 202021.25;

/// Encodes `height` rows of `width` (u, v) pairs taken `stride` floats apart.
pub fn encode(flow: &[f32], width: usize, height: usize, stride: usize) -> Vec<u8> {
    let mut bytes = Vec::with_capacity(12 + width * height * 8);
    bytes.extend_from_slice(&MAGIC.to_le_bytes());
    bytes.extend_from_slice(&(width as i32).to_le_bytes());
    bytes.extend_from_slice(&(height as i32).to_le_bytes());
    for row in flow.chunks(stride).take(height) {
        for v in &row[..2 * width] {
            bytes.extend_from_slice(&v.to_le_bytes());
        }
    }
    bytes
}

pub fn write(
    path: &std::path::Path,
    flow: &[f32],
    width: usize,
    height: usize,
    stride: usize,
) -> Result<()> {
    let io = |e: std::io::Error| Error::Io(format!("cannot write {}: {e}", path.display()));
    std::fs::File::create(path)
        .and_then(|mut f| f.write_all(&encode(flow, width, height, stride)))
        .map_err(io)
}

/// Reads a `.flo` file: `(width, height, interleaved flow)`.
pub fn read(path: &std::path::Path) -> Result<(usize, usize, Vec<f32>)> {
    let mut bytes = Vec::new();
    std::fs::File::open(path)
        .and_then(|mut f| f.read_to_end(&mut bytes))
        .map_err(|e| Error::Io(format!("cannot read {}: {e}", path.display())))?;
    decode(&bytes).map_err(|m| Error::InvalidArgument(format!("{}: {m}", path.display())))
}

pub fn decode(bytes: &[u8]) -> std::result::Result<(usize, usize, Vec<f32>), String> {
    let word = |i: usize| -> [u8; 4] { bytes[4 * i..4 * i + 4].try_into().unwrap() };
    if bytes.len() < 12 || f32::from_le_bytes(word(0)) != MAGIC {
        return Err("not a .flo file (bad magic)".into());
    }
    let (w, h) = (i32::from_le_bytes(word(1)), i32::from_le_bytes(word(2)));
    if w <= 0 || h <= 0 {
        return Err(format!("bad size {w}x{h}"));
    }
    let (w, h) = (w as usize, h as usize);
    if bytes.len() != 12 + w * h * 8 {
        return Err(format!(
            "{} bytes for a {w}x{h} flow, expected {}",
            bytes.len(),
            12 + w * h * 8
        ));
    }
    Ok((
        w,
        h,
        (0..2 * w * h)
            .map(|i| f32::from_le_bytes(word(3 + i)))
            .collect(),
    ))
}

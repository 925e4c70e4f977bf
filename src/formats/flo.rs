//! Middlebury `.flo` files: magic 202021.25, width, height (little-endian i32), then interleaved (u, v)
//! float32 rows.

use crate::error::Result;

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
    super::write_bytes(path, &encode(flow, width, height, stride))
}

/// Reads a `.flo` file: `(width, height, interleaved flow)`.
pub fn read(path: &std::path::Path) -> Result<(usize, usize, Vec<f32>)> {
    decode(&super::read_bytes(path)?).map_err(super::named(path))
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
    // Checked: a crafted header must not wrap the size into one that matches a short file.
    let expected = w
        .checked_mul(h)
        .and_then(|n| n.checked_mul(8))
        .and_then(|n| n.checked_add(12));
    if expected != Some(bytes.len()) {
        return Err(format!(
            "{} bytes for a {w}x{h} flow, expected {}",
            bytes.len(),
            expected.map_or("more than any file holds".to_string(), |n| n.to_string())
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

#[cfg(test)]
mod tests {
    /// Found by the fuzzer (fuzz/run.sh flo): a 1.6e9 x 1.8e9 header once overflowed the size check.
    #[test]
    fn a_size_that_overflows_is_refused() {
        let mut bytes = b"PIEH".to_vec();
        bytes.extend_from_slice(&0x6d6a_3f00i32.to_le_bytes());
        bytes.extend_from_slice(&0x6d00_0000i32.to_le_bytes());
        bytes.extend_from_slice(&[0; 8]);
        let e = super::decode(&bytes).unwrap_err();
        assert!(e.contains("more than any file holds"), "{e}");
    }
}

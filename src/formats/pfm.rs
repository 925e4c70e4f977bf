//! Portable float maps (PFM), as FlyingThings3D stores flow (`PF`, three channels: u, v, 0) and disparity
//! (`Pf`, one channel). The header is the magic, width, height and a scale whose sign gives the byte order
//! (negative: little-endian), each followed by whitespace; rows are stored bottom to top.

use super::FlowMap;
use crate::error::{invalid, Result};
use std::path::Path;

/// A decoded map: `height` rows of `width` pixels of `channels` (1 or 3) interleaved values, top row
/// first.
#[derive(Clone, Debug, PartialEq)]
pub struct Pfm {
    pub width: usize,
    pub height: usize,
    pub channels: usize,
    pub data: Vec<f32>,
}

impl Pfm {
    /// As flow: channels 0 and 1 of a three-channel map, or (−d, 0) of a disparity d; non-finite
    /// values are invalid pixels.
    pub fn to_flow(&self) -> Result<FlowMap> {
        if ![1, 3].contains(&self.channels)
            || self.data.len() != self.width * self.height * self.channels
        {
            return Err(invalid(format!(
                "a {}x{} map of {} channels with {} values is not a PFM flow or disparity",
                self.width,
                self.height,
                self.channels,
                self.data.len()
            )));
        }
        let (uv, valid): (Vec<[f32; 2]>, Vec<bool>) = self
            .data
            .chunks_exact(self.channels)
            .map(|p| {
                let uv = if self.channels == 1 {
                    [-p[0], 0.0]
                } else {
                    [p[0], p[1]]
                };
                (uv, uv.iter().all(|c| c.is_finite()))
            })
            .unzip();
        Ok(FlowMap {
            width: self.width,
            height: self.height,
            uv: uv.into_iter().flatten().collect(),
            valid,
        })
    }
}

/// The header's next whitespace-separated token, and the position just after it.
fn token(bytes: &[u8], mut at: usize) -> Option<(&str, usize)> {
    while bytes.get(at)?.is_ascii_whitespace() {
        at += 1;
    }
    let start = at;
    while at < bytes.len() && !bytes[at].is_ascii_whitespace() {
        at += 1;
    }
    Some((std::str::from_utf8(&bytes[start..at]).ok()?, at))
}

pub fn decode(bytes: &[u8]) -> std::result::Result<Pfm, String> {
    let truncated = || "truncated header".to_string();
    let (magic, at) = token(bytes, 0).ok_or_else(truncated)?;
    let channels = match magic {
        "PF" => 3,
        "Pf" => 1,
        _ => return Err("not a PFM file (magic is neither PF nor Pf)".into()),
    };
    let (width, at) = token(bytes, at).ok_or_else(truncated)?;
    let (height, at) = token(bytes, at).ok_or_else(truncated)?;
    let (scale, at) = token(bytes, at).ok_or_else(truncated)?;
    let dimension = |s: &str| s.parse::<usize>().ok().filter(|&n| n > 0);
    let (Some(width), Some(height)) = (dimension(width), dimension(height)) else {
        return Err(format!("bad size {width:?} x {height:?}"));
    };
    let scale: f32 = scale
        .parse()
        .ok()
        .filter(|s: &f32| s.is_finite() && *s != 0.0)
        .ok_or_else(|| format!("bad scale {scale:?} (a non-zero number)"))?;
    // Exactly one whitespace byte separates the scale from the data.
    let data = bytes.get(at + 1..).ok_or_else(truncated)?;
    let count = width
        .checked_mul(height)
        .and_then(|n| n.checked_mul(channels))
        .ok_or_else(|| format!("{width}x{height} is too large"))?;
    if Some(data.len()) != count.checked_mul(4) {
        return Err(format!(
            "{} data bytes for a {width}x{height}x{channels} map, expected {}",
            data.len(),
            count.saturating_mul(4)
        ));
    }
    let value = |word: &[u8]| {
        let word = word.try_into().unwrap();
        if scale < 0.0 {
            f32::from_le_bytes(word)
        } else {
            f32::from_be_bytes(word)
        }
    };
    let row_bytes = width * channels * 4;
    let data = data
        .chunks_exact(row_bytes)
        .rev()
        .flat_map(|row| row.chunks_exact(4).map(value))
        .collect();
    Ok(Pfm {
        width,
        height,
        channels,
        data,
    })
}

/// Little-endian PFM bytes (scale −1), rows bottom to top.
pub fn encode(map: &Pfm) -> std::result::Result<Vec<u8>, String> {
    let magic = match map.channels {
        3 => "PF",
        1 => "Pf",
        n => return Err(format!("{n} channels: PFM holds 1 or 3")),
    };
    let row = map.width * map.channels;
    if map.width == 0 || map.height == 0 || map.data.len() != row * map.height {
        return Err(format!(
            "{} values for a {}x{}x{} map",
            map.data.len(),
            map.width,
            map.height,
            map.channels
        ));
    }
    let mut bytes = format!("{magic}\n{} {}\n-1\n", map.width, map.height).into_bytes();
    for line in map.data.chunks_exact(row).rev() {
        bytes.extend(line.iter().flat_map(|v| v.to_le_bytes()));
    }
    Ok(bytes)
}

pub fn read(path: &Path) -> Result<Pfm> {
    decode(&super::read_bytes(path)?).map_err(super::named(path))
}

pub fn write(path: &Path, map: &Pfm) -> Result<()> {
    super::write_bytes(path, &encode(map).map_err(super::named(path))?)
}

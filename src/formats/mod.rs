//! The flow file formats users exchange: Middlebury `.flo` (read, write), KITTI 16-bit flow PNG (read,
//! write, with its valid bit) and PFM (read, write; FlyingThings3D flow and disparity). `read_flow` picks
//! the reader by the file's extension.

pub mod flo;
pub mod kitti;
pub mod pfm;

use crate::error::{invalid, Result};
use std::path::Path;

/// A flow field with a validity mask: `height` rows of `width` interleaved (u, v), and one flag per
/// pixel (ground truth often leaves pixels unknown).
#[derive(Clone, Debug, PartialEq)]
pub struct FlowMap {
    pub width: usize,
    pub height: usize,
    pub uv: Vec<f32>,
    pub valid: Vec<bool>,
}

impl FlowMap {
    /// A flow with every pixel valid.
    pub fn dense(width: usize, height: usize, uv: Vec<f32>) -> FlowMap {
        FlowMap {
            width,
            height,
            uv,
            valid: vec![true; width * height],
        }
    }
}

/// Middlebury's threshold: a `.flo` component above it marks an unknown flow.
pub const UNKNOWN_FLOW: f32 = 1e9;

/// Reads ground-truth flow by extension: `.flo` (components above 1e9 or not finite are unknown),
/// `.png` (KITTI, its valid bit), `.pfm` (three channels: u, v and an unused third; one channel: a
/// disparity d, read as the flow (−d, 0) of a left-to-right pair; non-finite values are unknown).
pub fn read_flow(path: &Path) -> Result<FlowMap> {
    let extension = path
        .extension()
        .and_then(|e| e.to_str())
        .unwrap_or("")
        .to_ascii_lowercase();
    match extension.as_str() {
        "flo" => {
            let (width, height, uv) = flo::read(path)?;
            let valid = uv
                .chunks_exact(2)
                .map(|p| p.iter().all(|c| c.abs() <= UNKNOWN_FLOW))
                .collect();
            Ok(FlowMap {
                width,
                height,
                uv,
                valid,
            })
        }
        "png" => kitti::read(path),
        "pfm" => pfm::read(path)?.to_flow(),
        _ => Err(invalid(format!(
            "{}: unknown flow format (expected .flo, a KITTI .png or .pfm)",
            path.display()
        ))),
    }
}

/// Reads a whole file, naming it in the error.
fn read_bytes(path: &Path) -> Result<Vec<u8>> {
    std::fs::read(path)
        .map_err(|e| crate::Error::Io(format!("cannot read {}: {e}", path.display())))
}

/// Writes a whole file, naming it in the error.
fn write_bytes(path: &Path, bytes: &[u8]) -> Result<()> {
    std::fs::write(path, bytes)
        .map_err(|e| crate::Error::Io(format!("cannot write {}: {e}", path.display())))
}

/// Prefixes a decoder's message with the file's name.
fn named(path: &Path) -> impl FnOnce(String) -> crate::Error + '_ {
    move |message| invalid(format!("{}: {message}", path.display()))
}

//! Decoding PNG and JPEG frames (the C API's `csflow_image_data_load`), bounded: a file may not declare
//! a side longer than a session can plan for, so a crafted header (a decompression bomb) costs nothing.

use crate::error::{Error, Result};
use crate::limits::MAX_SIDE;
use image::{DynamicImage, ImageReader, Limits};
use std::io::{BufRead, Seek};

fn decode(reader: ImageReader<impl BufRead + Seek>, what: &str) -> Result<DynamicImage> {
    let mut reader = reader
        .with_guessed_format()
        .map_err(|e| Error::Io(format!("cannot read image {what}: {e}")))?;
    let mut limits = Limits::default();
    limits.max_image_width = Some(MAX_SIDE as u32);
    limits.max_image_height = Some(MAX_SIDE as u32);
    reader.limits(limits);
    reader
        .decode()
        .map_err(|e| Error::Io(format!("cannot read image {what}: {e}")))
}

/// The image in file `path`.
pub fn open(path: &std::path::Path) -> Result<DynamicImage> {
    let reader = ImageReader::open(path)
        .map_err(|e| Error::Io(format!("cannot read image {}: {e}", path.display())))?;
    decode(reader, &path.display().to_string())
}

/// The image encoded in `bytes`.
pub fn from_bytes(bytes: &[u8]) -> Result<DynamicImage> {
    decode(ImageReader::new(std::io::Cursor::new(bytes)), "from memory")
}

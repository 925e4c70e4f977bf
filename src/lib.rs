//! csflow: the CSFlow optical-flow network (Shi et al., IV 2022) on CPUs, numerically faithful to the
//! official PyTorch implementation.
//!
//! ```no_run
//! use csflow::{Image, Model, PixelFormat, Session, SessionOptions, FlowOutput};
//! # fn main() -> csflow::Result<()> {
//! let model = Model::bundled()?;
//! let mut session = Session::new(&model, SessionOptions { max_width: 1024, max_height: 436, ..Default::default() })?;
//! # let (rgb1, rgb2) = (vec![0u8; 1024 * 436 * 3], vec![0u8; 1024 * 436 * 3]);
//! let frame1 = Image::packed(&rgb1, 1024, 436, PixelFormat::Rgb8)?;
//! let frame2 = Image::packed(&rgb2, 1024, 436, PixelFormat::Rgb8)?;
//! let mut flow = vec![0f32; 1024 * 436 * 2];
//! session.run(&frame1, &frame2, &mut FlowOutput::dense(&mut flow, 1024))?;
//! # Ok(()) }
//! ```

mod arena;
mod budget;
pub mod capi;
mod error;
pub mod flo;
pub mod kernels;
pub mod model;
mod quantize;
mod session;
pub mod visualize;
mod weights;

pub use budget::{Budget, RunReport, StopReason};
pub use error::{Error, Result};
pub use kernels::Isa;
pub use model::consistency::{Consistency, Plane, VALID};
pub use model::padding::PadMode;
pub use model::stream::PairReport;
pub use model::warm_start::WarmStart;
pub use quantize::{quantization_report, quantize, PointError, QuantizeOptions};
pub use session::{FlowOutput, Session, SessionOptions, Stream, StreamOptions, StreamOutput};
pub use weights::{ARCHITECTURE, FORMAT_VERSION};

use error::invalid;
use model::build::{Builder, QuantSource};
use model::csflow::Net;
use std::collections::BTreeMap;
use std::sync::Arc;

/// Arithmetic of a session: `F32` is the reference; `F16` stores every tensor as IEEE half and computes
/// in f32; `Int8` is the fixed-point profile (needs a model quantized by `csflow quantize`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum Precision {
    #[default]
    F32,
    F16,
    Int8,
}

impl Precision {
    pub fn parse(name: &str) -> Option<Precision> {
        match name.to_ascii_lowercase().as_str() {
            "f32" => Some(Precision::F32),
            "f16" => Some(Precision::F16),
            "int8" => Some(Precision::Int8),
            _ => None,
        }
    }
}

/// Pixel layouts accepted for input frames (8 bits per channel).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PixelFormat {
    Rgb8,
    Bgr8,
    Rgba8,
    Bgra8,
    Gray8,
}

impl PixelFormat {
    pub const fn bytes_per_pixel(self) -> usize {
        match self {
            PixelFormat::Rgb8 | PixelFormat::Bgr8 => 3,
            PixelFormat::Rgba8 | PixelFormat::Bgra8 => 4,
            PixelFormat::Gray8 => 1,
        }
    }
}

/// A borrowed 8-bit frame: `height` rows of `width` pixels, rows `stride` bytes apart.
#[derive(Clone, Copy, Debug)]
pub struct Image<'a> {
    pub data: &'a [u8],
    pub width: usize,
    pub height: usize,
    pub stride: usize,
    pub format: PixelFormat,
}

impl<'a> Image<'a> {
    pub fn new(
        data: &'a [u8],
        width: usize,
        height: usize,
        stride: usize,
        format: PixelFormat,
    ) -> Result<Image<'a>> {
        let image = Image {
            data,
            width,
            height,
            stride,
            format,
        };
        image.validate()?;
        Ok(image)
    }

    /// Rows packed back to back.
    pub fn packed(
        data: &'a [u8],
        width: usize,
        height: usize,
        format: PixelFormat,
    ) -> Result<Image<'a>> {
        Image::new(
            data,
            width,
            height,
            width * format.bytes_per_pixel(),
            format,
        )
    }

    pub(crate) fn validate(&self) -> Result<()> {
        if self.width == 0 || self.height == 0 {
            return Err(invalid(format!(
                "image is {}x{}: width and height must be positive",
                self.width, self.height
            )));
        }
        let row = self.width * self.format.bytes_per_pixel();
        if self.stride < row {
            return Err(invalid(format!(
                "image stride {} is less than a row of {} {:?} pixels ({row} bytes)",
                self.stride, self.width, self.format
            )));
        }
        let needed = (self.height - 1) * self.stride + row;
        if self.data.len() < needed {
            return Err(invalid(format!(
                "image buffer holds {} bytes, a {}x{} image with stride {} needs {needed}",
                self.data.len(),
                self.width,
                self.height,
                self.stride
            )));
        }
        Ok(())
    }
}

/// What a model file says about itself.
#[derive(Clone, Debug)]
pub struct ModelInfo {
    pub format_version: u32,
    pub architecture: String,
    pub default_iters: usize,
    pub precisions: Vec<Precision>,
    /// All `__metadata__` entries (training provenance and the like).
    pub metadata: BTreeMap<String, String>,
}

struct ModelInner {
    f32: Net<f32>,
    f16: Net<half::f16>,
    int8: Option<Net<u8>>,
    info: ModelInfo,
}

/// The network of one precision, as a session runs it.
#[derive(Clone, Copy)]
pub(crate) enum NetRef<'a> {
    F32(&'a Net<f32>),
    F16(&'a Net<half::f16>),
    Int8(&'a Net<u8>),
}

/// Loaded, immutable weights. Cloning is cheap; one model serves any number of sessions and threads.
#[derive(Clone)]
pub struct Model {
    inner: Arc<ModelInner>,
}

/// Iterations when neither the caller nor the model file says otherwise (the paper's timing setting).
pub const DEFAULT_ITERS: usize = 12;

#[cfg(feature = "bundled-model")]
static BUNDLED: &[u8] = include_bytes!("../models/csflow-default.safetensors");

/// The bytes of the model file compiled into the library, if this build has one.
pub fn bundled_model_bytes() -> Option<&'static [u8]> {
    #[cfg(feature = "bundled-model")]
    return Some(BUNDLED);
    #[cfg(not(feature = "bundled-model"))]
    None
}

impl Model {
    /// Parses and validates a model file held in memory (the bytes are not kept).
    pub fn from_bytes(bytes: &[u8]) -> Result<Model> {
        Model::from_weights(weights::WeightFile::parse(bytes)?)
    }

    pub(crate) fn from_weights(file: weights::WeightFile) -> Result<Model> {
        let default_iters = match file.metadata.get("default_iters") {
            Some(v) => v.trim().parse().ok().filter(|&n| n > 0).ok_or_else(|| {
                error::format_error(format!("default_iters {v:?} is not a positive integer"))
            })?,
            None => DEFAULT_ITERS,
        };
        let float = |file| Builder::new(file, QuantSource::Float);
        let int8 = match &file.int8 {
            Some(section) => {
                let b = Builder::new(&file, QuantSource::Load(section));
                let net = Net::load(&b);
                b.finish()?;
                Some(net)
            }
            None => None,
        };
        let mut precisions = vec![Precision::F32, Precision::F16];
        if int8.is_some() {
            precisions.push(Precision::Int8);
        }
        let info = ModelInfo {
            format_version: FORMAT_VERSION,
            architecture: ARCHITECTURE.to_string(),
            default_iters,
            precisions,
            metadata: file.metadata.clone(),
        };
        Ok(Model {
            inner: Arc::new(ModelInner {
                f32: Net::load(&float(&file)),
                f16: Net::load(&float(&file)),
                int8,
                info,
            }),
        })
    }

    pub fn from_file(path: impl AsRef<std::path::Path>) -> Result<Model> {
        let path = path.as_ref();
        let bytes = std::fs::read(path)
            .map_err(|e| Error::Io(format!("cannot read model {}: {e}", path.display())))?;
        Model::from_bytes(&bytes)
    }

    /// The weights compiled into the library (feature `bundled-model`): see the README for what they are.
    #[cfg(feature = "bundled-model")]
    pub fn bundled() -> Result<Model> {
        Model::from_bytes(BUNDLED)
    }

    #[cfg(not(feature = "bundled-model"))]
    pub fn bundled() -> Result<Model> {
        Err(Error::Unsupported(
            "this build has no bundled model (feature `bundled-model` is off)".into(),
        ))
    }

    pub fn info(&self) -> &ModelInfo {
        &self.inner.info
    }

    /// The network of `precision`, or why this model has none.
    pub(crate) fn net(&self, precision: Precision) -> Result<NetRef<'_>> {
        let inner = &*self.inner;
        Ok(match precision {
            Precision::F32 => NetRef::F32(&inner.f32),
            Precision::F16 => NetRef::F16(&inner.f16),
            Precision::Int8 => NetRef::Int8(inner.int8.as_ref().ok_or_else(|| {
                Error::Unsupported(
                    "this model has no int8 quantization: make one with `csflow quantize`".into(),
                )
            })?),
        })
    }
}

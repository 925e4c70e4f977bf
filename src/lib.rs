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

#![warn(clippy::undocumented_unsafe_blocks)]
#![deny(unsafe_op_in_unsafe_fn)]

mod arena;
mod budget;
pub mod capi;
mod error;
pub mod formats;
mod framing;
mod image_file;
mod kernels;
pub mod limits;
pub mod metrics;
mod model;
mod profile;
mod quantize;
mod release;
mod session;
pub mod threads;
pub mod visualize;
mod weights;
pub mod yuv;

pub use budget::{Budget, RunReport, StopReason};
pub use error::{Error, Result};
/// Middlebury `.flo` files (also `formats::flo`).
pub use formats::flo;
pub use kernels::Isa;
pub use model::consistency::{Consistency, PlaneMut, VALID};
pub use model::padding::PadMode;
pub use model::stream::PairReport;
pub use model::warm_start::WarmStart;
pub use profile::{Stage, StageTime, StageTimes};
pub use quantize::{
    point_group, quantization_report, quantize, quantize_with_log, sensitivity, FlowError,
    PointError, QuantReport, QuantizeOptions,
};
pub use session::{
    CancelHandle, EncoderBands, FlowOutput, Session, SessionOptions, Stream, StreamOptions,
    StreamOutput,
};
pub use threads::{CpuSet, WorkerPriority};
pub use weights::{ARCHITECTURE, FORMAT_VERSION};
pub use yuv::{Plane, YuvEncoding, YuvMatrix, YuvRange};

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

/// Pixel layouts accepted for input frames (8 bits per sample). The YUV formats are converted to RGB
/// with the session's [`YuvEncoding`] (see [`yuv`] for the exact formula).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PixelFormat {
    Rgb8,
    Bgr8,
    Rgba8,
    Bgra8,
    Gray8,
    /// 4:2:0, a Y plane and one plane of interleaved U, V pairs (even width and height).
    Nv12,
    /// NV12 with V before U in the chroma plane (Android camera default).
    Nv21,
    /// 4:2:0, three planes Y, U, V (also called YU12 / IYUV; even width and height).
    I420,
    /// 4:2:2 packed, Y0 U Y1 V per pair of pixels (YUY2; even width).
    Yuyv,
    /// 4:2:2 packed, U Y0 V Y1 per pair of pixels (even width).
    Uyvy,
}

impl PixelFormat {
    /// Bytes per pixel of the first (or only) plane.
    pub const fn bytes_per_pixel(self) -> usize {
        match self {
            PixelFormat::Rgb8 | PixelFormat::Bgr8 => 3,
            PixelFormat::Rgba8 | PixelFormat::Bgra8 => 4,
            PixelFormat::Yuyv | PixelFormat::Uyvy => 2,
            PixelFormat::Gray8 | PixelFormat::Nv12 | PixelFormat::Nv21 | PixelFormat::I420 => 1,
        }
    }

    /// Planes of a frame: 1, 2 (NV12, NV21) or 3 (I420).
    pub const fn planes(self) -> usize {
        match self {
            PixelFormat::Nv12 | PixelFormat::Nv21 => 2,
            PixelFormat::I420 => 3,
            _ => 1,
        }
    }
}

/// A borrowed 8-bit frame: `height` rows of `width` pixels, rows `stride` bytes apart; for the planar
/// formats `data` and `stride` are the Y plane and `chroma` holds the others.
#[derive(Clone, Copy, Debug)]
pub struct Image<'a> {
    pub data: &'a [u8],
    pub width: usize,
    pub height: usize,
    pub stride: usize,
    pub format: PixelFormat,
    /// NV12/NV21: `[UV plane, unused]`; I420: `[U plane, V plane]`; empty for one-plane formats.
    pub chroma: [Plane<'a>; 2],
}

impl<'a> Image<'a> {
    /// A frame in one buffer. Planar formats have their planes back to back: NV12/NV21 chroma rows
    /// `stride` apart after the `height` Y rows, I420's U then V rows `stride / 2` apart (the layout
    /// of V4L2's single-planar formats and of OpenCV's `(height·3/2) × width` YUV Mats).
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
            chroma: yuv::contiguous_chroma(format, data, height, stride)?,
        };
        image.validate()?;
        Ok(image)
    }

    /// A frame from its planes (`format.planes()` of them: Y, UV for NV12; Y, VU for NV21; Y, U, V
    /// for I420; the only one otherwise), each with its own stride.
    pub fn from_planes(
        planes: &[Plane<'a>],
        width: usize,
        height: usize,
        format: PixelFormat,
    ) -> Result<Image<'a>> {
        if planes.len() != format.planes() {
            return Err(invalid(format!(
                "a {format:?} frame has {} planes, {} given",
                format.planes(),
                planes.len()
            )));
        }
        let plane = |i: usize| planes.get(i).copied().unwrap_or_default();
        let image = Image {
            data: planes[0].data,
            width,
            height,
            stride: planes[0].stride,
            format,
            chroma: [plane(1), plane(2)],
        };
        image.validate()?;
        Ok(image)
    }

    /// Rows packed back to back (planar formats: planes too, see [`Image::new`]).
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
        yuv::validate_planes(self)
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
    f32: Option<Net<f32>>,
    f16: Option<Net<half::f16>>,
    int8: Option<Net<u8>>,
    /// Whether the file has an int8 section (built or not).
    had_int8: bool,
    info: ModelInfo,
}

/// The network of one precision, as a session runs it.
#[derive(Clone, Copy)]
pub(crate) enum NetRef<'a> {
    F32(&'a Net<f32>),
    F16(&'a Net<half::f16>),
    Int8(&'a Net<u8>),
}

impl NetRef<'_> {
    /// Whether the network runs its feature encoder in f32 inside another precision.
    pub(crate) fn float_features(&self) -> bool {
        match self {
            NetRef::F32(net) => net.float_features(),
            NetRef::F16(net) => net.float_features(),
            NetRef::Int8(net) => net.float_features(),
        }
    }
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
        Model::from_bytes_for(bytes, &[Precision::F32, Precision::F16, Precision::Int8])
    }

    /// `from_bytes`, building only the networks of `precisions` (each costs memory: about 21 MB for
    /// f32, 11 MB for f16, 6 MB for int8). Sessions of another precision get `Unsupported`. The whole
    /// file is still validated; an int8 section is checked against the network only when `Int8` is
    /// asked for.
    pub fn from_bytes_for(bytes: &[u8], precisions: &[Precision]) -> Result<Model> {
        let model = Model::from_weights_for(weights::WeightFile::parse(bytes)?, precisions);
        release::trim_heap();
        model
    }

    pub(crate) fn from_weights(file: weights::WeightFile) -> Result<Model> {
        Model::from_weights_for(file, &[Precision::F32, Precision::F16, Precision::Int8])
    }

    fn from_weights_for(file: weights::WeightFile, wanted: &[Precision]) -> Result<Model> {
        let default_iters = match file.metadata.get("default_iters") {
            Some(v) => v
                .trim()
                .parse()
                .ok()
                .filter(|n| (1..=limits::MAX_ITERS).contains(n))
                .ok_or_else(|| {
                    error::format_error(format!(
                        "default_iters {v:?} is not an integer in 1..={}",
                        limits::MAX_ITERS
                    ))
                })?,
            None => DEFAULT_ITERS,
        };
        let float = |file| Builder::new(file, QuantSource::Float);
        let int8 = match &file.int8 {
            Some(section) if wanted.contains(&Precision::Int8) => {
                let b = Builder::new(&file, QuantSource::Load(section));
                let net = Net::load(&b);
                section.check_all_used(&b.finish()?)?;
                Some(net)
            }
            _ => None,
        };
        let float = |p: Precision| wanted.contains(&p).then(|| float(&file));
        let (f32, f16) = (
            float(Precision::F32).map(|b| Net::load(&b)),
            float(Precision::F16).map(|b| Net::load(&b)),
        );
        let precisions = [
            (Precision::F32, f32.is_some()),
            (Precision::F16, f16.is_some()),
            (Precision::Int8, int8.is_some()),
        ]
        .into_iter()
        .filter_map(|(p, built)| built.then_some(p))
        .collect();
        let info = ModelInfo {
            format_version: FORMAT_VERSION,
            architecture: ARCHITECTURE.to_string(),
            default_iters,
            precisions,
            metadata: file.metadata.clone(),
        };
        Ok(Model {
            inner: Arc::new(ModelInner {
                f32,
                f16,
                int8,
                had_int8: file.int8.is_some(),
                info,
            }),
        })
    }

    /// Loads a model file. The file is read no further than its header says it extends, and not at all
    /// when it is larger than [`limits::MAX_MODEL_BYTES`].
    pub fn from_file(path: impl AsRef<std::path::Path>) -> Result<Model> {
        Model::from_file_for(path, &[Precision::F32, Precision::F16, Precision::Int8])
    }

    /// `from_file`, building only the networks of `precisions` (see `from_bytes_for`).
    pub fn from_file_for(
        path: impl AsRef<std::path::Path>,
        precisions: &[Precision],
    ) -> Result<Model> {
        let path = path.as_ref();
        let io =
            |e: std::io::Error| Error::Io(format!("cannot read model {}: {e}", path.display()));
        let file = std::fs::File::open(path).map_err(io)?;
        let meta = file.metadata().map_err(io)?;
        let bytes =
            framing::read(file, meta.is_file().then_some(meta.len())).map_err(|e| match e {
                Error::Io(m) => Error::Io(format!("{}: {m}", path.display())),
                Error::ModelFormat(m) => Error::ModelFormat(format!("{}: {m}", path.display())),
                other => other,
            })?;
        Model::from_bytes_for(&bytes, precisions)
    }

    /// The weights compiled into the library (feature `bundled-model`): see the README for what they are.
    #[cfg(feature = "bundled-model")]
    pub fn bundled() -> Result<Model> {
        Model::bundled_for(&[Precision::F32, Precision::F16, Precision::Int8])
    }

    /// `bundled`, building only the networks of `precisions` (see `from_bytes_for`).
    #[cfg(feature = "bundled-model")]
    pub fn bundled_for(precisions: &[Precision]) -> Result<Model> {
        let model = Model::from_bytes_for(BUNDLED, precisions);
        release::release_static(BUNDLED);
        model
    }

    #[cfg(not(feature = "bundled-model"))]
    pub fn bundled() -> Result<Model> {
        Model::bundled_for(&[])
    }

    #[cfg(not(feature = "bundled-model"))]
    pub fn bundled_for(_: &[Precision]) -> Result<Model> {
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
        let not_loaded = || {
            Error::Unsupported(format!(
                "this model was loaded without its {precision:?} network (Model::from_bytes_for)"
            ))
        };
        Ok(match precision {
            Precision::F32 => NetRef::F32(inner.f32.as_ref().ok_or_else(not_loaded)?),
            Precision::F16 => NetRef::F16(inner.f16.as_ref().ok_or_else(not_loaded)?),
            Precision::Int8 if inner.had_int8 => {
                NetRef::Int8(inner.int8.as_ref().ok_or_else(not_loaded)?)
            }
            Precision::Int8 => {
                return Err(Error::Unsupported(
                    "this model has no int8 quantization: make one with `csflow quantize`".into(),
                ))
            }
        })
    }
}

/// Hooks for the test-suite; not part of the API.
#[doc(hidden)]
pub mod testing {
    /// Makes the next run of `session` panic on its worker thread, as an engine bug would.
    pub fn panic_on_next_run(session: &mut crate::Session) {
        session.panic_next_run = true;
    }

    /// Decodes an image as `csflow_image_data_load` does (for the fuzzer): its size, or the error.
    pub fn decode_image(bytes: &[u8]) -> crate::Result<(u32, u32)> {
        let image = crate::image_file::from_bytes(bytes)?;
        Ok((image.width(), image.height()))
    }

    /// The kernels, for their tests against the scalar references. Every instruction set is reached
    /// through an [`IsaToken`](kernels::IsaToken), which only a CPU check makes.
    pub mod kernels {
        pub use crate::kernels::conv::{conv2d, conv2d_rows, PackedConv};
        pub use crate::kernels::dot::dot;
        pub use crate::kernels::dotconv::{channels_last, dot_conv, DotConv};
        pub use crate::kernels::element::{Element, Quant};
        pub use crate::kernels::isa::IsaToken;
        pub use crate::kernels::layout::Layout;
        pub use crate::kernels::microkernel::{rows_per_tile, Tile};
        pub use crate::kernels::qdot::dot_u8;
        pub use crate::kernels::qpack::{pack_int8_into, zero_sums_into};
        pub use crate::kernels::qtile::{q_rows_per_tile, QTile};
        pub use crate::kernels::qwinograd::{qwinograd_conv2d, QConv, SCRATCH as Q_SCRATCH};
        pub use crate::kernels::requant::{quantize_multiplier, requantize, Requant};
        pub use crate::kernels::shape::{ConvShape, Tap, TileRows, NR};
        pub use crate::kernels::simd::FloatElement;
    }
}

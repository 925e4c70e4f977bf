//! The C ABI (see include/csflow.h, generated from this module by cbindgen).
//!
//! This is the only module of the crate with `extern "C"` functions and FFI `unsafe`. Rules every
//! entry point follows:
//! - it returns a [`CsflowStatus`] (except the pure queries: version, status strings, free functions);
//! - its body runs inside `catch_unwind`, so no panic crosses the boundary; a panic is reported as
//!   `CSFLOW_STATUS_INTERNAL`, and a session whose run panicked is poisoned;
//! - it records a message for the calling thread (cleared on success), read with `csflow_last_error`;
//! - enumerations coming from C are plain `int32_t` fields, checked as integers before use;
//! - versioned structs start with `struct_size` and are read with [`read_versioned`].

#![allow(clippy::missing_safety_doc)]

pub(crate) mod os;
mod stream;
mod util;

pub use stream::*;

use crate::{
    CancelHandle, CpuSet, EncoderBands, FlowOutput, Isa, Model, PadMode, PixelFormat, Precision,
    Session, SessionOptions, WorkerPriority, YuvEncoding, YuvMatrix, YuvRange,
};
use std::ffi::{c_char, c_void};
use util::{
    cstr_path, entry, fail, read_versioned, write_versioned, Fail, FrameDesc, OutPtr,
    MAX_STRUCT_SIZE,
};
use util::{Entered, Guarded};

/// Major version of the library this header belongs to.
pub const CSFLOW_VERSION_MAJOR: u32 = 0;
/// Minor version of the library this header belongs to.
pub const CSFLOW_VERSION_MINOR: u32 = 1;
/// Patch version of the library this header belongs to.
pub const CSFLOW_VERSION_PATCH: u32 = 0;
/// Version of the binary interface declared by this header. It changes on every incompatible change
/// and is the number in the shared library's SONAME (`libcsflow.so.1`). Pass it to `csflow_check_abi`.
pub const CSFLOW_ABI_VERSION: u32 = 1;

const fn parse_u32(s: &str) -> u32 {
    let b = s.as_bytes();
    let (mut i, mut v) = (0, 0u32);
    while i < b.len() {
        v = v * 10 + (b[i] - b'0') as u32;
        i += 1;
    }
    v
}
const _: () = assert!(
    CSFLOW_VERSION_MAJOR == parse_u32(env!("CARGO_PKG_VERSION_MAJOR"))
        && CSFLOW_VERSION_MINOR == parse_u32(env!("CARGO_PKG_VERSION_MINOR"))
        && CSFLOW_VERSION_PATCH == parse_u32(env!("CARGO_PKG_VERSION_PATCH")),
    "CSFLOW_VERSION_* in src/capi/mod.rs must equal the version in Cargo.toml"
);

/// Result of every csflow function that can fail. The values are fixed and never reused.
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum CsflowStatus {
    /// Success.
    Ok = 0,
    /// A required pointer argument (or a pointer inside a descriptor) is NULL.
    NullArgument = 1,
    /// An argument is out of range or inconsistent: unknown enumeration value, bad `struct_size`,
    /// bad stride, frames of different sizes, frame too small, misaligned buffer.
    InvalidArgument = 2,
    /// Well formed, but this build, CPU or OS cannot do it (e.g. INT8 on a model without an int8
    /// calibration, a `struct_size` from a newer header that sets fields this library does not know,
    /// a build without the bundled model, worker affinity or scheduling the OS refuses).
    Unsupported = 3,
    /// The model file or buffer is not a valid csflow model.
    ModelFormat = 4,
    /// Reading a file failed.
    Io = 5,
    /// A frame is larger than the `max_width` x `max_height` the session was created for.
    SizeExceedsPlan = 6,
    /// Memory for a session could not be allocated.
    OutOfMemory = 7,
    /// A bug in csflow (including a caught panic). Please report it with the message.
    Internal = 8,
    /// The session panicked in an earlier run and refuses further runs; free it and create another.
    SessionPoisoned = 9,
    /// The caller was compiled against an incompatible header (`csflow_check_abi`).
    AbiMismatch = 10,
    /// Another thread is using the session right now (sessions are one thread at a time); nothing
    /// was done. Not an error of the session: it stays usable.
    Busy = 11,
    /// The run was stopped by `csflow_session_cancel`; its outputs are unspecified. The session
    /// stays usable.
    Cancelled = 12,
}

/// Pixel layouts of input frames, 8 bits per sample. Values for `CsflowImage.pixel_format` and
/// `CsflowPlanarImage.pixel_format`. The YUV formats (5 and up) are converted to RGB inside the
/// engine with the session's `yuv_matrix` and `yuv_range` (exact integer formula in the README);
/// chroma is upsampled by nearest neighbour (each 2x2 block, or 2x1 pair for 4:2:2, shares one
/// chroma sample, as in OpenCV's cvtColor).
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum CsflowPixelFormat {
    /// R, G, B (3 bytes per pixel).
    Rgb8 = 0,
    /// B, G, R (3 bytes per pixel): OpenCV's `CV_8UC3`.
    Bgr8 = 1,
    /// R, G, B, A (4 bytes per pixel); alpha is ignored.
    Rgba8 = 2,
    /// B, G, R, A (4 bytes per pixel); alpha is ignored.
    Bgra8 = 3,
    /// One grey channel (1 byte per pixel), used for all three colour inputs.
    Gray8 = 4,
    /// 4:2:0: a Y plane, then a plane of interleaved U, V bytes at half width and height. Even width
    /// and height. In a `CsflowImage` the UV rows follow the `height` Y rows, `stride` bytes apart.
    Nv12 = 5,
    /// NV12 with V before U (Android's camera default).
    Nv21 = 6,
    /// 4:2:0: planes Y, U, V (YU12 / IYUV), chroma planes at half width and height. Even width and
    /// height. In a `CsflowImage` the U rows, then the V rows, follow the Y rows, `stride / 2` bytes
    /// apart (`stride` must be even).
    I420 = 7,
    /// 4:2:2 packed: Y0 U Y1 V for each pair of pixels (YUY2), 2 bytes per pixel. Even width.
    Yuyv = 8,
    /// 4:2:2 packed: U Y0 V Y1 for each pair of pixels, 2 bytes per pixel. Even width.
    Uyvy = 9,
}

/// YCbCr matrix of YUV frames. Values for `CsflowSessionOptions.yuv_matrix`.
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum CsflowYuvMatrix {
    /// ITU-R BT.601 (SD video, most cameras, OpenCV's cvtColor). The default.
    Bt601 = 0,
    /// ITU-R BT.709 (HD video).
    Bt709 = 1,
}

/// Code range of YUV frames. Values for `CsflowSessionOptions.yuv_range`.
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum CsflowYuvRange {
    /// Limited ("video") range: Y 16..235, U and V 16..240. The default.
    Limited = 0,
    /// Full ("PC", JPEG) range: 0..255.
    Full = 1,
}

/// Whether a session's encoders run their half-resolution blocks in row bands, holding one
/// half-resolution tensor instead of two; results are the same bit for bit. Values for
/// `CsflowSessionOptions.encoder_bands`.
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum CsflowEncoderBands {
    /// In bands where an encoder's half-resolution buffer would exceed 64 MiB and banding saves
    /// memory (f32 from about a million padded pixels, f16 from two, int8 from four): at 1920x1080
    /// in f32 a 244 instead of a 324 MiB arena, and 43% more encoder work. The default.
    Auto = 0,
    /// Never: whole tensors, the fastest encoders.
    Never = 1,
}

/// Scheduling of a session's worker threads (Linux). Values for `CsflowSessionOptions.sched_policy`.
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum CsflowSchedPolicy {
    /// Inherit the creating thread's policy and priority (`sched_priority` must be 0). The default.
    Inherit = 0,
    /// `SCHED_OTHER` with nice value `sched_priority` (-20..19; below the caller's needs
    /// CAP_SYS_NICE or RLIMIT_NICE).
    Other = 1,
    /// `SCHED_FIFO` at real-time priority `sched_priority` (1..99; needs CAP_SYS_NICE or
    /// RLIMIT_RTPRIO).
    Fifo = 2,
    /// `SCHED_RR` at real-time priority `sched_priority` (1..99; same privileges).
    Rr = 3,
}

/// Arithmetic of a session. Values for `CsflowSessionOptions.precision` and bits (`1u << value`) of
/// `CsflowModelInfo.precisions`. INT8 needs a model with an int8 calibration (the bundled one has it;
/// make one with `csflow quantize`); without it, creating the session gives `CSFLOW_STATUS_UNSUPPORTED`.
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum CsflowPrecision {
    /// 32-bit floating point, numerically faithful to the reference network.
    F32 = 0,
    /// Every stored tensor as IEEE half, arithmetic in f32.
    F16 = 1,
    /// 8-bit fixed point: uint8 activations, int8 weights, int32 accumulation.
    Int8 = 2,
}

/// Where the rows padding a frame to a multiple of 8 go. Values for `CsflowSessionOptions.pad_mode`.
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum CsflowPadMode {
    /// Rows split between top and bottom (Sintel evaluation). The default.
    Sintel = 0,
    /// All padding rows at the bottom (KITTI evaluation).
    Kitti = 1,
}

/// Instruction-set families. Values for `CsflowSessionOptions.max_isa` (a cap; the environment
/// variable `CSFLOW_MAX_ISA` can lower it further) and `CsflowSessionInfo.isa` (what is used).
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum CsflowIsa {
    /// No cap: the widest family the CPU supports (only valid as a cap).
    Auto = 0,
    /// Portable scalar code.
    Scalar = 1,
    /// AVX2 + FMA + F16C.
    Avx2 = 2,
    /// AVX-512 F, BW and VL (with AVX2's).
    Avx512 = 3,
    /// AVX-512 with VNNI (int8 dot products).
    Vnni = 4,
}

/// Flags of `csflow_model_load_memory`.
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum CsflowModelMemoryFlags {
    /// The bytes are parsed and copied; the buffer may be freed as soon as the call returns.
    Copy = 0,
    /// Borrow the buffer. The model converts all weights into its own memory while loading, so the
    /// buffer is not retained either: it too may be freed as soon as the call returns.
    Borrow = 1,
}

/// A C enum whose values arrive as `int` fields: decoded against its declared values, never against
/// bare numbers, so that a value added to the enum has to be handled where it is decoded.
pub(crate) trait CEnum: Copy + 'static {
    const NAME: &'static str;
    const ALL: &'static [Self];
    fn value(self) -> i32;
    fn from_value(v: i32) -> Option<Self> {
        Self::ALL.iter().copied().find(|e| e.value() == v)
    }
}

macro_rules! c_enum {
    ($t:ident: $($v:ident),+ $(,)?) => {
        impl CEnum for $t {
            const NAME: &'static str = stringify!($t);
            const ALL: &'static [$t] = &[$($t::$v),+];
            fn value(self) -> i32 {
                self as i32
            }
        }
    };
}
pub(crate) use c_enum;

c_enum!(CsflowStatus: Ok, NullArgument, InvalidArgument, Unsupported, ModelFormat, Io,
    SizeExceedsPlan, OutOfMemory, Internal, SessionPoisoned, AbiMismatch, Busy, Cancelled);
c_enum!(CsflowPixelFormat: Rgb8, Bgr8, Rgba8, Bgra8, Gray8, Nv12, Nv21, I420, Yuyv, Uyvy);
c_enum!(CsflowYuvMatrix: Bt601, Bt709);
c_enum!(CsflowYuvRange: Limited, Full);
c_enum!(CsflowSchedPolicy: Inherit, Other, Fifo, Rr);
c_enum!(CsflowPrecision: F32, F16, Int8);
c_enum!(CsflowPadMode: Sintel, Kitti);
c_enum!(CsflowIsa: Auto, Scalar, Avx2, Avx512, Vnni);
c_enum!(CsflowEncoderBands: Auto, Never);

/// The error for a value of `field` that is not one of `E`'s.
pub(crate) fn unknown_value<E: CEnum>(field: &str, v: i32) -> Fail {
    let last = E::ALL.iter().map(|e| e.value()).max().unwrap_or(0);
    fail::invalid(format!(
        "unknown {field} value {v} ({} is 0..={last})",
        E::NAME
    ))
}

/// Size of the first version of `CsflowSessionOptions`; smaller `struct_size` values are rejected.
pub const CSFLOW_SESSION_OPTIONS_SIZE_V1: usize = 56;
/// Size of the second version of `CsflowSessionOptions` (YUV encoding, worker affinity and
/// scheduling appended).
pub const CSFLOW_SESSION_OPTIONS_SIZE_V2: usize = 88;
/// Size of the third version of `CsflowSessionOptions` (`encoder_bands` appended).
pub const CSFLOW_SESSION_OPTIONS_SIZE_V3: usize = 96;
/// Size of the first version of `CsflowPlanarImage`.
pub const CSFLOW_PLANAR_IMAGE_SIZE_V1: usize = 72;
/// Size of the first version of `CsflowModelInfo`.
pub const CSFLOW_MODEL_INFO_SIZE_V1: usize = 56;
/// Size of the first version of `CsflowSessionInfo`.
pub const CSFLOW_SESSION_INFO_SIZE_V1: usize = 40;
/// Size of the first version of `CsflowFlowOutput`.
pub const CSFLOW_FLOW_OUTPUT_SIZE_V1: usize = 40;
/// Required alignment, in bytes, of caller-provided arena memory.
pub const CSFLOW_ARENA_ALIGNMENT: usize = 64;

/// Loaded, immutable model weights. Opaque. Thread-safe: any number of threads and sessions may use
/// one model at the same time. Sessions keep their own reference, so a model may be freed while
/// sessions made from it are still in use.
pub struct CsflowModel {
    model: Model,
}

/// One camera's worth of planned memory and worker threads. Opaque. One thread at a time: a session
/// may move between threads, but a call that finds another thread inside the same session returns
/// `CSFLOW_STATUS_BUSY` and does nothing (detected, never undefined behaviour). The exceptions are
/// `csflow_session_cancel`, which any thread may call at any time, and `csflow_session_free`, which
/// must not race with any other call on the session.
pub struct CsflowSession {
    cancel: CancelHandle,
    /// What `csflow_session_get_info` reports, fixed at creation (it reads nothing a run writes).
    info: CsflowSessionInfo,
    state: Guarded<SessionState>,
}

struct SessionState {
    session: Session<'static>,
    /// Why the session refuses work: the message of a panic in this layer that poisoned it (the
    /// engine's own panics poison the Rust session, which then refuses runs itself).
    poisoned: Option<String>,
}

impl CsflowSession {
    fn enter(&self) -> Result<Entered<'_, SessionState>, Fail> {
        self.state.enter("session")
    }
}

/// A decoded image file (see `csflow_image_data_load`). Opaque; owns its pixels.
pub struct CsflowImageData {
    pixels: Vec<u8>,
    width: u32,
    height: u32,
    format: CsflowPixelFormat,
}

/// What a model file says about itself (`csflow_model_get_info`). Versioned: set `struct_size` to
/// `sizeof(CsflowModelInfo)` before the call.
#[repr(C)]
#[derive(Clone, Copy)]
pub struct CsflowModelInfo {
    /// In: `sizeof(CsflowModelInfo)` as the caller knows it (at least `CSFLOW_MODEL_INFO_SIZE_V1`).
    pub struct_size: usize,
    /// Version of the csflow weight-file format.
    pub format_version: u32,
    /// Refinement iterations a session uses when `CsflowSessionOptions.iterations` is 0.
    pub default_iterations: u32,
    /// Bit set of available precisions: bit `1u << CSFLOW_PRECISION_F32` and so on.
    pub precisions: u32,
    /// Always 0.
    pub reserved: u32,
    /// Network architecture name, NUL-terminated (e.g. "csflow").
    pub architecture: [c_char; 32],
}

/// Options of a session. Versioned: fill with `csflow_session_options_default`, then change fields.
/// Fields may be appended in later versions; a library accepts a `struct_size` from an older header
/// (at least `CSFLOW_SESSION_OPTIONS_SIZE_V1`, the missing fields take their defaults) and from a newer
/// one as long as every byte it does not know is zero (otherwise `CSFLOW_STATUS_UNSUPPORTED`).
#[repr(C)]
#[derive(Clone, Copy)]
pub struct CsflowSessionOptions {
    /// `sizeof(CsflowSessionOptions)`; set by `csflow_session_options_default`.
    pub struct_size: usize,
    /// Largest frame width the session accepts (1..=16384); its memory is planned for it. Default 1024.
    pub max_width: u32,
    /// Largest frame height the session accepts (1..=16384). Default 440.
    pub max_height: u32,
    /// Refinement iterations per frame (at most 100); 0 (default) takes the model's
    /// `default_iterations` (which a model file may set to at most 100).
    pub iterations: u32,
    /// Worker threads of the session (at most 256); 0 (default) uses every core.
    pub threads: u32,
    /// A `CsflowPrecision` value. Default `CSFLOW_PRECISION_F32`.
    pub precision: i32,
    /// A `CsflowPadMode` value. Default `CSFLOW_PAD_MODE_SINTEL`.
    pub pad_mode: i32,
    /// A `CsflowIsa` value: the widest instruction set to use. Default `CSFLOW_ISA_AUTO`.
    pub max_isa: i32,
    /// Must be 0.
    pub reserved: u32,
    /// Optional caller-owned arena: NULL (default) lets the session allocate its own. Otherwise at
    /// least `csflow_session_arena_size` bytes, aligned to `CSFLOW_ARENA_ALIGNMENT`, not touched by
    /// the caller and kept alive until the session is freed.
    pub arena: *mut c_void,
    /// Size in bytes of `arena`; 0 when `arena` is NULL.
    pub arena_size: usize,
    /// Version 2 (`CSFLOW_SESSION_OPTIONS_SIZE_V2`) from here; a version-1 struct gets the defaults.
    /// A `CsflowYuvMatrix` value for YUV frames. Default `CSFLOW_YUV_MATRIX_BT601`.
    pub yuv_matrix: i32,
    /// A `CsflowYuvRange` value for YUV frames. Default `CSFLOW_YUV_RANGE_LIMITED`.
    pub yuv_range: i32,
    /// Optional CPU indices (0..1023) the worker threads may run on, `cpu_core_count` of them; NULL
    /// (default) inherits the creating thread's affinity. Read during `csflow_session_create` only.
    /// If the OS does not grant exactly this set (a CPU offline or outside the process's cpuset),
    /// session creation fails with `CSFLOW_STATUS_UNSUPPORTED` and a message naming it.
    pub cpu_cores: *const u32,
    /// Entries at `cpu_cores`; 0 when it is NULL.
    pub cpu_core_count: usize,
    /// A `CsflowSchedPolicy` value for the worker threads. Default `CSFLOW_SCHED_POLICY_INHERIT`.
    /// When the OS refuses it (no privilege), session creation fails with
    /// `CSFLOW_STATUS_UNSUPPORTED` naming the error: a real-time caller learns it at start-up, not
    /// from missed deadlines; to accept best effort, retry with `CSFLOW_SCHED_POLICY_INHERIT`.
    pub sched_policy: i32,
    /// The nice value (`CSFLOW_SCHED_POLICY_OTHER`) or real-time priority (`FIFO`, `RR`).
    pub sched_priority: i32,
    /// Version 3 (`CSFLOW_SESSION_OPTIONS_SIZE_V3`) from here; older structs get the defaults.
    /// A `CsflowEncoderBands` value. Default `CSFLOW_ENCODER_BANDS_AUTO`.
    pub encoder_bands: i32,
    /// Must be 0.
    pub reserved_v3: u32,
}

/// What a session resolved its options to (`csflow_session_get_info`). Versioned like
/// `CsflowModelInfo`.
#[repr(C)]
#[derive(Clone, Copy)]
pub struct CsflowSessionInfo {
    /// In: `sizeof(CsflowSessionInfo)` as the caller knows it.
    pub struct_size: usize,
    /// Largest frame the session accepts.
    pub max_width: u32,
    pub max_height: u32,
    /// Iterations per frame actually used.
    pub iterations: u32,
    /// The `CsflowIsa` the kernels use (never `CSFLOW_ISA_AUTO`).
    pub isa: i32,
    /// The `CsflowPrecision` of the session.
    pub precision: i32,
    /// The `CsflowPadMode` of the session.
    pub pad_mode: i32,
    /// Arena bytes the session works in.
    pub arena_size: usize,
}

/// A borrowed 8-bit frame in one buffer: `height` rows of `width` pixels, rows `stride` bytes apart
/// (the layout of an OpenCV `cv::Mat`: `data`, `step`, `cols`, `rows`). Not versioned: new layouts
/// become new pixel formats. The planar YUV formats (NV12, NV21, I420) have their planes back to
/// back in it (see `CsflowPixelFormat`; the layout of V4L2's single-planar formats and of OpenCV's
/// `(height * 3 / 2) x width` YUV Mats); planes in separate buffers, or with their own strides, go in
/// a `CsflowPlanarImage`.
#[repr(C)]
#[derive(Clone, Copy)]
pub struct CsflowImage {
    /// First pixel of the first row; at least `(height - 1) * stride + width * bytes_per_pixel`
    /// readable bytes (one-plane formats), or every plane's rows (planar formats).
    pub data: *const c_void,
    /// Bytes from one row to the next, at least `width * bytes_per_pixel`.
    pub stride: usize,
    pub width: u32,
    pub height: u32,
    /// A `CsflowPixelFormat` value.
    pub pixel_format: i32,
}

/// A borrowed frame whose planes have their own buffers and strides (for `csflow_session_run_planar`).
/// Versioned: zero it and set `struct_size` to `sizeof(CsflowPlanarImage)` (C: `CsflowPlanarImage f =
/// {0};`, C++: `CsflowPlanarImage f{};`, then `f.struct_size = sizeof f;`).
#[repr(C)]
#[derive(Clone, Copy)]
pub struct CsflowPlanarImage {
    /// `sizeof(CsflowPlanarImage)` as the caller knows it (at least `CSFLOW_PLANAR_IMAGE_SIZE_V1`).
    pub struct_size: usize,
    pub width: u32,
    pub height: u32,
    /// A `CsflowPixelFormat` value (any of them).
    pub pixel_format: i32,
    /// Must be 0.
    pub reserved: u32,
    /// The planes: NV12 Y, UV; NV21 Y, VU; I420 Y, U, V; one-plane formats only `planes[0]`. Unused
    /// entries must be NULL.
    pub planes: [*const c_void; 3],
    /// Bytes from one row of each plane to the next (at least its row: `width` for Y, `width` for the
    /// NV12/NV21 chroma plane, `width / 2` for I420's); 0 for unused planes.
    pub strides: [usize; 3],
}

/// Where `csflow_session_run_ex` writes its results. Versioned: set `struct_size` to
/// `sizeof(CsflowFlowOutput)` and every unused pointer to NULL (C: `CsflowFlowOutput out = {0};`,
/// C++: `CsflowFlowOutput out{};`, then `out.struct_size = sizeof out;`).
#[repr(C)]
#[derive(Clone, Copy)]
pub struct CsflowFlowOutput {
    /// `sizeof(CsflowFlowOutput)` as the caller knows it.
    pub struct_size: usize,
    /// Required: full-resolution flow, interleaved (u, v) float pairs in pixels (the layout of
    /// `CV_32FC2` and `.flo`), 4-byte aligned, `(height - 1) * flow_stride + 8 * width` bytes.
    pub flow: *mut f32,
    /// Bytes from one row of `flow` to the next: a multiple of 4, at least `8 * width`.
    pub flow_stride: usize,
    /// Optional (NULL): final flow at 1/8 resolution, in 1/8-scale pixels, on the padded grid of
    /// `csflow_low_res_size` (dense rows, 2 floats per cell).
    pub low: *mut f32,
    /// Optional (NULL): the cross-strip initial flow on the same 1/8 grid.
    pub initial: *mut f32,
}

const _: () = {
    assert!(std::mem::size_of::<CsflowSessionOptions>() == CSFLOW_SESSION_OPTIONS_SIZE_V3);
    assert!(std::mem::size_of::<CsflowPlanarImage>() == CSFLOW_PLANAR_IMAGE_SIZE_V1);
    assert!(std::mem::size_of::<CsflowModelInfo>() == CSFLOW_MODEL_INFO_SIZE_V1);
    assert!(std::mem::size_of::<CsflowSessionInfo>() == CSFLOW_SESSION_INFO_SIZE_V1);
    assert!(std::mem::size_of::<CsflowFlowOutput>() == CSFLOW_FLOW_OUTPUT_SIZE_V1);
    assert!(MAX_STRUCT_SIZE >= 1024);
};

impl CsflowSessionOptions {
    fn defaults() -> CsflowSessionOptions {
        let d = SessionOptions::default();
        CsflowSessionOptions {
            struct_size: std::mem::size_of::<CsflowSessionOptions>(),
            max_width: d.max_width as u32,
            max_height: d.max_height as u32,
            iterations: 0,
            threads: 0,
            precision: CsflowPrecision::F32 as i32,
            pad_mode: CsflowPadMode::Sintel as i32,
            max_isa: CsflowIsa::Auto as i32,
            reserved: 0,
            arena: std::ptr::null_mut(),
            arena_size: 0,
            yuv_matrix: CsflowYuvMatrix::Bt601 as i32,
            yuv_range: CsflowYuvRange::Limited as i32,
            cpu_cores: std::ptr::null(),
            cpu_core_count: 0,
            sched_policy: CsflowSchedPolicy::Inherit as i32,
            sched_priority: 0,
            encoder_bands: CsflowEncoderBands::Auto as i32,
            reserved_v3: 0,
        }
    }

    fn yuv(&self) -> Result<YuvEncoding, Fail> {
        let matrix = match CEnum::from_value(self.yuv_matrix) {
            Some(CsflowYuvMatrix::Bt601) => YuvMatrix::Bt601,
            Some(CsflowYuvMatrix::Bt709) => YuvMatrix::Bt709,
            None => {
                return Err(unknown_value::<CsflowYuvMatrix>(
                    "yuv_matrix",
                    self.yuv_matrix,
                ))
            }
        };
        let range = match CEnum::from_value(self.yuv_range) {
            Some(CsflowYuvRange::Limited) => YuvRange::Limited,
            Some(CsflowYuvRange::Full) => YuvRange::Full,
            None => return Err(unknown_value::<CsflowYuvRange>("yuv_range", self.yuv_range)),
        };
        Ok(YuvEncoding { matrix, range })
    }

    unsafe fn affinity(&self) -> Result<Option<CpuSet>, Fail> {
        if self.cpu_cores.is_null() != (self.cpu_core_count == 0) {
            return Err(fail::invalid(format!(
                "options.cpu_cores is {:?} with cpu_core_count {}: give both or neither",
                self.cpu_cores, self.cpu_core_count
            )));
        }
        if self.cpu_cores.is_null() {
            return Ok(None);
        }
        if self.cpu_core_count > CpuSet::CAPACITY {
            return Err(fail::invalid(format!(
                "options.cpu_core_count {} is more than the {} CPUs csflow can name",
                self.cpu_core_count,
                CpuSet::CAPACITY
            )));
        }
        // SAFETY: the caller guarantees `cpu_core_count` readable indices at `cpu_cores` (checked
        // non-NULL) during the call.
        let cores = unsafe { std::slice::from_raw_parts(self.cpu_cores, self.cpu_core_count) };
        let mut list = [0usize; CpuSet::CAPACITY];
        for (dst, &c) in list.iter_mut().zip(cores) {
            *dst = c as usize;
        }
        Ok(Some(CpuSet::from_cores(&list[..cores.len()])?))
    }

    fn priority(&self) -> Result<Option<WorkerPriority>, Fail> {
        let p = self.sched_priority;
        Ok(match CEnum::from_value(self.sched_policy) {
            Some(CsflowSchedPolicy::Inherit) if p == 0 => None,
            Some(CsflowSchedPolicy::Inherit) => {
                return Err(fail::invalid(format!(
                    "options.sched_priority is {p} with CSFLOW_SCHED_POLICY_INHERIT: it must be 0"
                )))
            }
            Some(CsflowSchedPolicy::Other) => Some(WorkerPriority::Nice(p)),
            Some(CsflowSchedPolicy::Fifo) => Some(WorkerPriority::Fifo(p)),
            Some(CsflowSchedPolicy::Rr) => Some(WorkerPriority::RoundRobin(p)),
            None => {
                return Err(unknown_value::<CsflowSchedPolicy>(
                    "sched_policy",
                    self.sched_policy,
                ))
            }
        })
    }

    unsafe fn to_rust(self) -> Result<SessionOptions, Fail> {
        let precision = match CEnum::from_value(self.precision) {
            Some(CsflowPrecision::F32) => Precision::F32,
            Some(CsflowPrecision::F16) => Precision::F16,
            Some(CsflowPrecision::Int8) => Precision::Int8,
            None => {
                return Err(unknown_value::<CsflowPrecision>(
                    "precision",
                    self.precision,
                ))
            }
        };
        let pad_mode = match CEnum::from_value(self.pad_mode) {
            Some(CsflowPadMode::Sintel) => PadMode::Sintel,
            Some(CsflowPadMode::Kitti) => PadMode::Kitti,
            None => return Err(unknown_value::<CsflowPadMode>("pad_mode", self.pad_mode)),
        };
        let max_isa = match CEnum::from_value(self.max_isa) {
            Some(CsflowIsa::Auto) => None,
            Some(CsflowIsa::Scalar) => Some(Isa::Scalar),
            Some(CsflowIsa::Avx2) => Some(Isa::Avx2),
            Some(CsflowIsa::Avx512) => Some(Isa::Avx512),
            Some(CsflowIsa::Vnni) => Some(Isa::Vnni),
            None => return Err(unknown_value::<CsflowIsa>("max_isa", self.max_isa)),
        };
        for (name, value) in [
            ("reserved", self.reserved),
            ("reserved_v3", self.reserved_v3),
        ] {
            if value != 0 {
                return Err(fail::invalid(format!(
                    "options.{name} is {value}, it must be 0"
                )));
            }
        }
        let encoder_bands = match CEnum::from_value(self.encoder_bands) {
            Some(CsflowEncoderBands::Auto) => EncoderBands::Auto,
            Some(CsflowEncoderBands::Never) => EncoderBands::Never,
            None => {
                let value = self.encoder_bands;
                return Err(unknown_value::<CsflowEncoderBands>("encoder_bands", value));
            }
        };
        if self.arena.is_null() != (self.arena_size == 0) {
            return Err(fail::invalid(format!(
                "options.arena is {:?} with arena_size {}: give both or neither",
                self.arena, self.arena_size
            )));
        }
        Ok(SessionOptions {
            max_width: self.max_width as usize,
            max_height: self.max_height as usize,
            iters: self.iterations as usize,
            threads: self.threads as usize,
            pad_mode,
            precision,
            max_isa,
            yuv: self.yuv()?,
            // SAFETY: `cpu_cores` is this function's caller's to keep readable (same contract).
            affinity: unsafe { self.affinity() }?,
            priority: self.priority()?,
            encoder_bands,
        })
    }
}

fn precision_value(p: Precision) -> i32 {
    match p {
        Precision::F32 => CsflowPrecision::F32 as i32,
        Precision::F16 => CsflowPrecision::F16 as i32,
        Precision::Int8 => CsflowPrecision::Int8 as i32,
    }
}

fn pixel_format(value: i32, what: &str) -> Result<PixelFormat, Fail> {
    Ok(match CEnum::from_value(value) {
        Some(CsflowPixelFormat::Rgb8) => PixelFormat::Rgb8,
        Some(CsflowPixelFormat::Bgr8) => PixelFormat::Bgr8,
        Some(CsflowPixelFormat::Rgba8) => PixelFormat::Rgba8,
        Some(CsflowPixelFormat::Bgra8) => PixelFormat::Bgra8,
        Some(CsflowPixelFormat::Gray8) => PixelFormat::Gray8,
        Some(CsflowPixelFormat::Nv12) => PixelFormat::Nv12,
        Some(CsflowPixelFormat::Nv21) => PixelFormat::Nv21,
        Some(CsflowPixelFormat::I420) => PixelFormat::I420,
        Some(CsflowPixelFormat::Yuyv) => PixelFormat::Yuyv,
        Some(CsflowPixelFormat::Uyvy) => PixelFormat::Uyvy,
        None => {
            let e = unknown_value::<CsflowPixelFormat>("pixel_format", value);
            return Err(Fail::new(e.status, format!("{what}: {}", e.message)));
        }
    })
}

// ---------------------------------------------------------------------------------------------
// Version, status, errors
// ---------------------------------------------------------------------------------------------

/// Version of the loaded library as "MAJOR.MINOR.PATCH".
///
/// @return A static NUL-terminated string; never NULL, never to be freed. Thread-safe.
#[no_mangle]
pub extern "C" fn csflow_version() -> *const c_char {
    concat!(env!("CARGO_PKG_VERSION"), "\0").as_ptr().cast()
}

/// The ABI version of the loaded library (`CSFLOW_ABI_VERSION` it was built with). Thread-safe.
#[no_mangle]
pub extern "C" fn csflow_abi_version() -> u32 {
    CSFLOW_ABI_VERSION
}

/// Checks at start-up that the loaded library implements the ABI the caller was compiled against:
/// call as `csflow_check_abi(CSFLOW_ABI_VERSION)`.
///
/// @param abi_version The caller's `CSFLOW_ABI_VERSION`.
/// @return `CSFLOW_STATUS_OK`, or `CSFLOW_STATUS_ABI_MISMATCH` (message names both versions).
///         Thread-safe.
#[no_mangle]
pub extern "C" fn csflow_check_abi(abi_version: u32) -> CsflowStatus {
    entry("csflow_check_abi", || {
        if abi_version == CSFLOW_ABI_VERSION {
            Ok(())
        } else {
            Err(Fail::new(
                CsflowStatus::AbiMismatch,
                format!(
                    "the program was compiled against csflow ABI {abi_version}, the loaded library {} implements ABI {CSFLOW_ABI_VERSION}",
                    env!("CARGO_PKG_VERSION")
                ),
            ))
        }
    })
}

/// A short English description of a status value (e.g. "size exceeds plan").
///
/// @param status Any integer; values that are not a `CsflowStatus` give "unknown status".
/// @return A static NUL-terminated string; never NULL, never to be freed. Thread-safe.
#[no_mangle]
pub extern "C" fn csflow_status_str(status: i32) -> *const c_char {
    let s: &'static std::ffi::CStr = match CEnum::from_value(status) {
        Some(CsflowStatus::Ok) => c"ok",
        Some(CsflowStatus::NullArgument) => c"null argument",
        Some(CsflowStatus::InvalidArgument) => c"invalid argument",
        Some(CsflowStatus::Unsupported) => c"unsupported",
        Some(CsflowStatus::ModelFormat) => c"model format error",
        Some(CsflowStatus::Io) => c"i/o error",
        Some(CsflowStatus::SizeExceedsPlan) => c"size exceeds plan",
        Some(CsflowStatus::OutOfMemory) => c"out of memory",
        Some(CsflowStatus::Internal) => c"internal error",
        Some(CsflowStatus::SessionPoisoned) => c"session poisoned",
        Some(CsflowStatus::AbiMismatch) => c"abi mismatch",
        Some(CsflowStatus::Busy) => c"busy",
        Some(CsflowStatus::Cancelled) => c"cancelled",
        None => c"unknown status",
    };
    s.as_ptr()
}

/// Copies the calling thread's last error message: the message of the most recent csflow call on
/// this thread that failed, naming the function and the problem ("csflow_session_run: size exceeds
/// plan: frame 2048x436 is larger than ..."). Every status-returning call except this one clears it
/// on success, so after `CSFLOW_STATUS_OK` it is "".
///
/// @param buffer Where to copy the message; may be NULL when `buffer_size` is 0. The copy is
///        truncated to `buffer_size - 1` bytes and always NUL-terminated when `buffer_size > 0`.
/// @param buffer_size Bytes available at `buffer`.
/// @param needed Optional (may be NULL): receives the bytes the whole message needs, NUL included.
/// @return `CSFLOW_STATUS_OK`, also when truncated (compare `*needed` with `buffer_size`);
///         `CSFLOW_STATUS_NULL_ARGUMENT` if `buffer` is NULL while `buffer_size > 0`. Never changes
///         the stored message. Thread-safe (each thread has its own message).
#[no_mangle]
pub unsafe extern "C" fn csflow_last_error(
    buffer: *mut c_char,
    buffer_size: usize,
    needed: *mut usize,
) -> CsflowStatus {
    // SAFETY: the caller's pointers satisfy `copy_last_error`'s contract, which is this entry point's.
    unsafe { util::copy_last_error(buffer, buffer_size, needed) }
}

/// Bytes per pixel of a `CsflowPixelFormat` value, in its first (or only) plane.
///
/// @param pixel_format A `CsflowPixelFormat` value (checked).
/// @param bytes_per_pixel Receives 1 (GRAY8 and the Y plane of NV12, NV21, I420), 2 (YUYV, UYVY), 3
///        or 4.
/// @return `CSFLOW_STATUS_OK`, `CSFLOW_STATUS_NULL_ARGUMENT`, `CSFLOW_STATUS_INVALID_ARGUMENT` for an
///         unknown value. Thread-safe.
#[no_mangle]
pub unsafe extern "C" fn csflow_pixel_format_size(
    pixel_format: i32,
    bytes_per_pixel: *mut usize,
) -> CsflowStatus {
    entry("csflow_pixel_format_size", || {
        let out = OutPtr::new(bytes_per_pixel, "bytes_per_pixel")?;
        let format = pixel_format_checked(pixel_format)?;
        out.write(format.bytes_per_pixel());
        Ok(())
    })
}

fn pixel_format_checked(value: i32) -> Result<PixelFormat, Fail> {
    pixel_format(value, "pixel_format")
}

// ---------------------------------------------------------------------------------------------
// Models
// ---------------------------------------------------------------------------------------------

fn new_model(model: crate::Result<Model>, out: OutPtr<*mut CsflowModel>) -> Result<(), Fail> {
    let model = model?;
    out.write(Box::into_raw(Box::new(CsflowModel { model })));
    Ok(())
}

/// Loads a model from a csflow weight file (safetensors written by tools/convert.py).
///
/// @param path NUL-terminated file name (bytes as the OS takes them; UTF-8 on Windows).
/// @param model Receives the new model, to be released with `csflow_model_free`; set to NULL on
///        failure.
/// @return `CSFLOW_STATUS_OK`, `CSFLOW_STATUS_NULL_ARGUMENT`, `CSFLOW_STATUS_IO` (cannot read the file),
///         `CSFLOW_STATUS_MODEL_FORMAT` (not a valid model; a file over 256 MiB, or whose header
///         announces more, is refused before it is read, so a device or endless stream is safe).
///         Thread-safe.
#[no_mangle]
pub unsafe extern "C" fn csflow_model_load_file(
    path: *const c_char,
    model: *mut *mut CsflowModel,
) -> CsflowStatus {
    entry("csflow_model_load_file", || {
        let out = OutPtr::new_nulled(model, "model")?;
        // SAFETY: `path` is NULL or a NUL-terminated string (caller contract); NULL is reported.
        let path = unsafe { cstr_path(path, "path") }?;
        new_model(Model::from_file(path), out)
    })
}

/// Loads a model from a weight file held in memory.
///
/// @param data The file's bytes. Not retained: whatever the flags, the model copies and converts all
///        it needs while loading, so `data` may be freed as soon as the call returns.
/// @param size Bytes at `data`.
/// @param flags A `CsflowModelMemoryFlags` value (`CSFLOW_MODEL_MEMORY_FLAGS_COPY` or `..._BORROW`).
/// @param model Receives the new model (release with `csflow_model_free`); NULL on failure.
/// @return `CSFLOW_STATUS_OK`, `CSFLOW_STATUS_NULL_ARGUMENT`, `CSFLOW_STATUS_INVALID_ARGUMENT` (unknown
///         flags), `CSFLOW_STATUS_MODEL_FORMAT` (corrupt or foreign buffer). Thread-safe.
#[no_mangle]
pub unsafe extern "C" fn csflow_model_load_memory(
    data: *const c_void,
    size: usize,
    flags: u32,
    model: *mut *mut CsflowModel,
) -> CsflowStatus {
    entry("csflow_model_load_memory", || {
        let out = OutPtr::new_nulled(model, "model")?;
        if data.is_null() {
            return Err(fail::null("data"));
        }
        if flags > CsflowModelMemoryFlags::Borrow as u32 {
            return Err(fail::invalid(format!(
                "unknown flags value {flags} (CsflowModelMemoryFlags is 0..=1)"
            )));
        }
        if size > isize::MAX as usize {
            return Err(fail::invalid(format!(
                "size {size} is larger than any buffer"
            )));
        }
        // SAFETY: the caller guarantees `size` readable bytes at `data` for the call.
        let bytes = unsafe { std::slice::from_raw_parts(data.cast::<u8>(), size) };
        new_model(Model::from_bytes(bytes), out)
    })
}

/// Loads the model compiled into the library (the default weights; see the README).
///
/// @param model Receives the new model (release with `csflow_model_free`); NULL on failure.
/// @return `CSFLOW_STATUS_OK`, `CSFLOW_STATUS_NULL_ARGUMENT`, `CSFLOW_STATUS_UNSUPPORTED` (a build
///         without the bundled model). Thread-safe.
#[no_mangle]
pub unsafe extern "C" fn csflow_model_load_bundled(model: *mut *mut CsflowModel) -> CsflowStatus {
    entry("csflow_model_load_bundled", || {
        let out = OutPtr::new_nulled(model, "model")?;
        new_model(Model::bundled(), out)
    })
}

/// Releases a model. Sessions created from it stay valid (they hold their own reference).
///
/// @param model A model from a `csflow_model_load_*` function, or NULL (then nothing happens). Must
///        not be used afterwards, nor freed twice; no other thread may be using this handle.
#[no_mangle]
pub unsafe extern "C" fn csflow_model_free(model: *mut CsflowModel) {
    if !model.is_null() {
        // SAFETY: `model` came from Box::into_raw in new_model and is released once.
        let _ = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            // SAFETY: `model` came from Box::into_raw in new_model and is released once (caller
            // contract).
            drop(unsafe { Box::from_raw(model) })
        }));
    }
}

/// Describes a model.
///
/// @param model The model.
/// @param info Caller's struct with `struct_size` set (at least `CSFLOW_MODEL_INFO_SIZE_V1`); the
///        known fields are filled, bytes beyond them up to `struct_size` are zeroed.
/// @return `CSFLOW_STATUS_OK`, `CSFLOW_STATUS_NULL_ARGUMENT`, `CSFLOW_STATUS_INVALID_ARGUMENT` (bad
///         `struct_size`). Thread-safe.
#[no_mangle]
pub unsafe extern "C" fn csflow_model_get_info(
    model: *const CsflowModel,
    info: *mut CsflowModelInfo,
) -> CsflowStatus {
    entry("csflow_model_get_info", || {
        // SAFETY: a live model or NULL (caller contract); NULL is reported.
        let model = unsafe { util::as_ref(model, "model") }?;
        let i = model.model.info();
        let mut out = CsflowModelInfo {
            struct_size: 0,
            format_version: i.format_version,
            default_iterations: u32::try_from(i.default_iters).unwrap_or(u32::MAX),
            precisions: i
                .precisions
                .iter()
                .fold(0, |m, p| m | 1u32 << precision_value(*p)),
            reserved: 0,
            architecture: [0; 32],
        };
        for (dst, src) in out
            .architecture
            .iter_mut()
            .zip(i.architecture.bytes().take(31))
        {
            *dst = src as c_char;
        }
        // SAFETY: `info` is NULL or a writable versioned struct of its `struct_size` (caller contract).
        unsafe { write_versioned(info, "info", CSFLOW_MODEL_INFO_SIZE_V1, out) }
    })
}

// ---------------------------------------------------------------------------------------------
// Sessions
// ---------------------------------------------------------------------------------------------

/// Fills `options` with the defaults of this version (1024x440 maximum, model's iterations, all
/// cores, F32, Sintel padding, no ISA cap, own arena, BT.601 limited-range YUV, workers inheriting the
/// creating thread's affinity and scheduling) and sets `struct_size` to
/// `sizeof(CsflowSessionOptions)`.
///
/// @param options The caller's struct; every field is overwritten.
/// @return `CSFLOW_STATUS_OK`, `CSFLOW_STATUS_NULL_ARGUMENT`. Thread-safe.
#[no_mangle]
pub unsafe extern "C" fn csflow_session_options_default(
    options: *mut CsflowSessionOptions,
) -> CsflowStatus {
    entry("csflow_session_options_default", || {
        OutPtr::new(options, "options")?.write(CsflowSessionOptions::defaults());
        Ok(())
    })
}

unsafe fn read_options(options: *const CsflowSessionOptions) -> Result<CsflowSessionOptions, Fail> {
    if options.is_null() {
        return Ok(CsflowSessionOptions::defaults());
    }
    // SAFETY: a versioned struct of at least its `struct_size` bytes (this function's contract).
    unsafe {
        read_versioned(
            options,
            "options",
            CSFLOW_SESSION_OPTIONS_SIZE_V1,
            CsflowSessionOptions::defaults(),
        )
    }
}

/// Bytes of arena memory a session with these options needs (for `CsflowSessionOptions.arena`).
///
/// @param model The model the session will use.
/// @param options The options, or NULL for the defaults. Their `arena` fields are ignored.
/// @param arena_size Receives the size in bytes.
/// @return `CSFLOW_STATUS_OK`, `CSFLOW_STATUS_NULL_ARGUMENT`, `CSFLOW_STATUS_INVALID_ARGUMENT` (bad
///         `struct_size`, unknown enumeration value, zero max size), `CSFLOW_STATUS_UNSUPPORTED`.
///         Thread-safe.
#[no_mangle]
pub unsafe extern "C" fn csflow_session_arena_size(
    model: *const CsflowModel,
    options: *const CsflowSessionOptions,
    arena_size: *mut usize,
) -> CsflowStatus {
    entry("csflow_session_arena_size", || {
        // SAFETY: a live model or NULL (caller contract); NULL is reported.
        let model = unsafe { util::as_ref(model, "model") }?;
        let out = OutPtr::new(arena_size, "arena_size")?;
        // SAFETY: NULL or a versioned struct of at least its `struct_size` (caller contract).
        let mut o = unsafe { read_options(options) }?;
        o.arena = std::ptr::null_mut();
        o.arena_size = 0;
        // SAFETY: the options' `cpu_cores` are the caller's to keep readable for the call.
        out.write(unsafe { o.to_rust() }?.arena_bytes_for(&model.model)?);
        Ok(())
    })
}

/// Creates a session: plans and allocates (or takes the caller's) memory for frames up to
/// `max_width` x `max_height` and starts its worker threads. Running it allocates nothing.
///
/// @param model The model; the session keeps its own reference to it.
/// @param options The options (see `csflow_session_options_default`), or NULL for the defaults. Read
///        during the call only; but a caller arena it names must outlive the session.
/// @param session Receives the new session (release with `csflow_session_free`); NULL on failure.
/// @return `CSFLOW_STATUS_OK`, `CSFLOW_STATUS_NULL_ARGUMENT`, `CSFLOW_STATUS_INVALID_ARGUMENT` (bad
///         `struct_size`, unknown enumeration value, zero max size, arena too small or misaligned,
///         CPU index above 1023, nice value or real-time priority out of range),
///         `CSFLOW_STATUS_UNSUPPORTED` (INT8 without an int8 calibration in the model, unknown
///         non-zero option fields, worker affinity or scheduling refused by the OS: the message
///         names the worker, the request and the OS error), `CSFLOW_STATUS_OUT_OF_MEMORY`,
///         `CSFLOW_STATUS_INTERNAL` (threads could not start). Thread-safe.
#[no_mangle]
pub unsafe extern "C" fn csflow_session_create(
    model: *const CsflowModel,
    options: *const CsflowSessionOptions,
    session: *mut *mut CsflowSession,
) -> CsflowStatus {
    entry("csflow_session_create", || {
        let out = OutPtr::new_nulled(session, "session")?;
        // SAFETY: a live model or NULL (caller contract); NULL is reported.
        let model = unsafe { util::as_ref(model, "model") }?;
        // SAFETY: NULL or a versioned struct of at least its `struct_size` (caller contract).
        let o = unsafe { read_options(options) }?;
        // SAFETY: the options' `cpu_cores` are the caller's to keep readable for the call.
        let rust = unsafe { o.to_rust() }?;
        // SAFETY: `caller_arena`'s contract is this entry point's: the caller's arena outlives the
        // session and is used by nothing else.
        let inner = match unsafe { caller_arena(&o)? } {
            None => Session::new(&model.model, rust)?,
            Some(arena) => Session::with_arena(&model.model, rust, arena)?,
        };
        out.write(Box::into_raw(Box::new(CsflowSession {
            cancel: inner.cancel_handle(),
            info: session_info(&inner),
            state: Guarded::new(SessionState {
                session: inner,
                poisoned: None,
            }),
        })));
        Ok(())
    })
}

/// The caller arena `o` names, checked, or `None` for an arena of the library's own.
///
/// # Safety
/// The caller guarantees `arena_size` bytes at `arena`, unused by anyone else and alive until the
/// handle made with it is freed, which drops the slice before returning.
unsafe fn caller_arena(o: &CsflowSessionOptions) -> Result<Option<&'static mut [f32]>, Fail> {
    if o.arena.is_null() {
        return Ok(None);
    }
    if !(o.arena as usize).is_multiple_of(CSFLOW_ARENA_ALIGNMENT) {
        return Err(fail::invalid(format!(
            "options.arena {:?} is not aligned to {CSFLOW_ARENA_ALIGNMENT} bytes",
            o.arena
        )));
    }
    if o.arena_size > isize::MAX as usize {
        return Err(fail::invalid(format!(
            "options.arena_size {} is larger than any buffer",
            o.arena_size
        )));
    }
    // SAFETY: see the function's contract; the alignment is checked above. The 'static lifetime is
    // that contract.
    Ok(Some(unsafe {
        std::slice::from_raw_parts_mut(o.arena.cast::<f32>(), o.arena_size / 4)
    }))
}

/// Releases a session and its threads (and stops using a caller arena, which may then be freed).
///
/// @param session A session from `csflow_session_create` (poisoned ones too), or NULL (nothing
///        happens). Not to be used afterwards, nor freed twice, nor while another thread uses it.
#[no_mangle]
pub unsafe extern "C" fn csflow_session_free(session: *mut CsflowSession) {
    if !session.is_null() {
        // SAFETY: `session` came from Box::into_raw in csflow_session_create, released once.
        let _ = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            // SAFETY: `session` came from Box::into_raw in csflow_session_create and is released once (caller
            // contract).
            drop(unsafe { Box::from_raw(session) })
        }));
    }
}

/// Stops the run in progress on `session`: it returns `CSFLOW_STATUS_CANCELLED` at its next
/// refinement-iteration boundary (within about one iteration's time). A cancel when no run is in
/// progress does nothing; it is not remembered for the next run.
///
/// @param session The session. Any thread may call this at any time, also while another thread is
///        inside `csflow_session_run` on the same session (but not during or after
///        `csflow_session_free`).
/// @return `CSFLOW_STATUS_OK` (whether or not a run was in progress), `CSFLOW_STATUS_NULL_ARGUMENT`.
#[no_mangle]
pub unsafe extern "C" fn csflow_session_cancel(session: *const CsflowSession) -> CsflowStatus {
    entry("csflow_session_cancel", || {
        // SAFETY: a live session (caller contract); only its atomic cancel handle is touched.
        unsafe { util::as_ref(session, "session") }?.cancel.cancel();
        Ok(())
    })
}

fn session_info(s: &Session) -> CsflowSessionInfo {
    let o = s.options();
    CsflowSessionInfo {
        struct_size: 0,
        max_width: o.max_width as u32,
        max_height: o.max_height as u32,
        iterations: u32::try_from(s.iters()).unwrap_or(u32::MAX),
        isa: match s.isa() {
            Isa::Scalar => CsflowIsa::Scalar as i32,
            Isa::Avx2 => CsflowIsa::Avx2 as i32,
            Isa::Avx512 => CsflowIsa::Avx512 as i32,
            Isa::Vnni => CsflowIsa::Vnni as i32,
        },
        precision: precision_value(o.precision),
        pad_mode: match o.pad_mode {
            PadMode::Sintel => CsflowPadMode::Sintel as i32,
            PadMode::Kitti => CsflowPadMode::Kitti as i32,
        },
        arena_size: s.arena_bytes(),
    }
}

/// Describes what a session resolved its options to.
///
/// @param session The session.
/// @param info Caller's struct with `struct_size` set (at least `CSFLOW_SESSION_INFO_SIZE_V1`).
/// @return `CSFLOW_STATUS_OK`, `CSFLOW_STATUS_NULL_ARGUMENT`, `CSFLOW_STATUS_INVALID_ARGUMENT` (bad
///         `struct_size`). Thread-safe: the information is fixed when the session is created.
#[no_mangle]
pub unsafe extern "C" fn csflow_session_get_info(
    session: *const CsflowSession,
    info: *mut CsflowSessionInfo,
) -> CsflowStatus {
    entry("csflow_session_get_info", || {
        // SAFETY: a live session (caller contract); `info` is immutable after creation.
        let s = unsafe { util::as_ref(session, "session") }?;
        // SAFETY: `info` is checked and written by write_versioned per its contract.
        unsafe { write_versioned(info, "info", CSFLOW_SESSION_INFO_SIZE_V1, s.info) }
    })
}

/// Size of the 1/8-resolution grid of `CsflowFlowOutput.low` / `.initial` for a frame size:
/// `ceil(width / 8)` x `ceil(height / 8)` cells of 2 floats.
///
/// @param width,height The frame size (both positive).
/// @param low_width,low_height Receive the grid size.
/// @return `CSFLOW_STATUS_OK`, `CSFLOW_STATUS_NULL_ARGUMENT`, `CSFLOW_STATUS_INVALID_ARGUMENT` (zero
///         size). Thread-safe.
#[no_mangle]
pub unsafe extern "C" fn csflow_low_res_size(
    width: u32,
    height: u32,
    low_width: *mut u32,
    low_height: *mut u32,
) -> CsflowStatus {
    entry("csflow_low_res_size", || {
        let w = OutPtr::new(low_width, "low_width")?;
        let h = OutPtr::new(low_height, "low_height")?;
        if width == 0 || height == 0 {
            return Err(fail::invalid(format!(
                "frame {width}x{height}: width and height must be positive"
            )));
        }
        w.write(width.div_ceil(8));
        h.write(height.div_ceil(8));
        Ok(())
    })
}

/// Computes the optical flow from `frame1` to `frame2` at full input resolution.
/// Equivalent to `csflow_session_run_ex` with only `flow` and `flow_stride` set.
///
/// @param session The session (one thread at a time).
/// @param frame1,frame2 The two frames: same size, at most the session's maximum, at least 121x121,
///        any pixel formats. Read only; they may be the same buffer.
/// @param flow Output: interleaved (u, v) floats, 4-byte aligned, `(height - 1) * flow_stride +
///        8 * width` bytes, not overlapping the frames. Unspecified contents on failure.
/// @param flow_stride Bytes between output rows: a multiple of 4, at least `8 * width` (a `CV_32FC2`
///        `cv::Mat`'s `step`).
/// @return See `csflow_session_run_ex`.
#[no_mangle]
pub unsafe extern "C" fn csflow_session_run(
    session: *mut CsflowSession,
    frame1: *const CsflowImage,
    frame2: *const CsflowImage,
    flow: *mut f32,
    flow_stride: usize,
) -> CsflowStatus {
    let output = CsflowFlowOutput {
        struct_size: std::mem::size_of::<CsflowFlowOutput>(),
        flow,
        flow_stride,
        low: std::ptr::null_mut(),
        initial: std::ptr::null_mut(),
    };
    // SAFETY: the caller's pointers satisfy `run`'s contract, which is this entry point's.
    unsafe { run("csflow_session_run", session, frame1, frame2, &output, None) }
}

/// Computes the optical flow from `frame1` to `frame2`, optionally with the 1/8-resolution results.
/// Allocates nothing. A panic inside the engine (a csflow bug) is caught, reported as
/// `CSFLOW_STATUS_INTERNAL`, and poisons the session.
///
/// @param session The session; not to be used by another thread during the call.
/// @param frame1,frame2 The two frames (see `csflow_session_run`).
/// @param output Where to write (see `CsflowFlowOutput`); read during the call only.
/// @return `CSFLOW_STATUS_OK`; `CSFLOW_STATUS_NULL_ARGUMENT` (a NULL handle, descriptor, `data` or
///         `flow`); `CSFLOW_STATUS_INVALID_ARGUMENT` (unknown pixel format, frames of different
///         sizes, frame smaller than 121x121, bad stride, short or misaligned buffer, bad
///         `struct_size`); `CSFLOW_STATUS_SIZE_EXCEEDS_PLAN` (frame larger than the session's
///         maximum); `CSFLOW_STATUS_UNSUPPORTED` (unknown non-zero output fields);
///         `CSFLOW_STATUS_INTERNAL` (caught panic); `CSFLOW_STATUS_SESSION_POISONED` (a previous run
///         panicked).
#[no_mangle]
pub unsafe extern "C" fn csflow_session_run_ex(
    session: *mut CsflowSession,
    frame1: *const CsflowImage,
    frame2: *const CsflowImage,
    output: *const CsflowFlowOutput,
) -> CsflowStatus {
    // SAFETY: the caller's pointers satisfy `read_output`'s and `run`'s contracts, which are this
    // entry point's.
    match unsafe { read_output("csflow_session_run_ex", output) } {
        // SAFETY: as above: the entry point's contract is `run`'s.
        Ok(output) => unsafe {
            run(
                "csflow_session_run_ex",
                session,
                frame1,
                frame2,
                &output,
                None,
            )
        },
        Err(status) => status,
    }
}

/// `csflow_session_run_ex` for frames whose planes have their own buffers and strides (e.g. NV12
/// from a decoder or camera driver with separate Y and UV planes). Allocates nothing.
///
/// @param session The session; not to be used by another thread during the call.
/// @param frame1,frame2 The two frames (see `CsflowPlanarImage`): same size, any pixel formats.
/// @param output Where to write (see `CsflowFlowOutput`); read during the call only.
/// @return As `csflow_session_run_ex`; also `CSFLOW_STATUS_INVALID_ARGUMENT` for an odd width or
///         height where the format subsamples chroma, a bad `struct_size`, or a plane given that the
///         format does not have; `CSFLOW_STATUS_NULL_ARGUMENT` for a missing plane.
#[no_mangle]
pub unsafe extern "C" fn csflow_session_run_planar(
    session: *mut CsflowSession,
    frame1: *const CsflowPlanarImage,
    frame2: *const CsflowPlanarImage,
    output: *const CsflowFlowOutput,
) -> CsflowStatus {
    // SAFETY: the caller's pointers satisfy `read_output`'s and `run`'s contracts, which are this
    // entry point's.
    match unsafe { read_output("csflow_session_run_planar", output) } {
        // SAFETY: as above: the entry point's contract is `run`'s.
        Ok(output) => unsafe {
            run(
                "csflow_session_run_planar",
                session,
                frame1,
                frame2,
                &output,
                None,
            )
        },
        Err(status) => status,
    }
}

unsafe fn read_output(
    name: &'static str,
    output: *const CsflowFlowOutput,
) -> Result<CsflowFlowOutput, CsflowStatus> {
    let empty = CsflowFlowOutput {
        struct_size: 0,
        flow: std::ptr::null_mut(),
        flow_stride: 0,
        low: std::ptr::null_mut(),
        initial: std::ptr::null_mut(),
    };
    entry_value(name, || {
        // SAFETY: NULL or a versioned struct of at least its `struct_size` (this function's contract).
        unsafe { read_versioned(output, "output", CSFLOW_FLOW_OUTPUT_SIZE_V1, empty) }
    })
}

fn entry_value<T>(
    name: &'static str,
    f: impl FnOnce() -> Result<T, Fail>,
) -> Result<T, CsflowStatus> {
    let mut value = None;
    let status = entry(name, || {
        value = Some(f()?);
        Ok(())
    });
    value.ok_or(status)
}

/// A run's per-call budget (replacing the session's for the call) and where its report goes.
struct Reporting {
    budget: Option<crate::Budget>,
    report: *mut stream::CsflowRunReport,
}

unsafe fn run<F: FrameDesc>(
    name: &'static str,
    session: *mut CsflowSession,
    frame1: *const F,
    frame2: *const F,
    output: &CsflowFlowOutput,
    reporting: Option<Reporting>,
) -> CsflowStatus {
    entry(name, || {
        // SAFETY: a live session (caller contract); its state is reached only through `enter`.
        let mut s = unsafe { util::as_ref(session.cast_const(), "session") }?.enter()?;
        if let Some(why) = &s.poisoned {
            return Err(Fail::new(
                CsflowStatus::SessionPoisoned,
                format!("the session is poisoned by a panic in an earlier run ({why}); free it and create a new one"),
            ));
        }
        // SAFETY: the descriptors and their planes are checked by these readers per their contracts.
        let (f1, f2) = unsafe { (F::read(frame1, "frame1")?, F::read(frame2, "frame2")?) };
        if (f1.width, f1.height) != (f2.width, f2.height) {
            return Err(fail::invalid(format!(
                "frames differ in size: {}x{} and {}x{}",
                f1.width, f1.height, f2.width, f2.height
            )));
        }
        let (w, h) = (f1.width, f1.height);
        let image1 = f1.image()?;
        let image2 = f2.image()?;
        let low_len = 2 * w.div_ceil(8) * h.div_ceil(8);
        // SAFETY: as above: pointers, sizes and alignment are checked against the frame size.
        let (flow, low, initial) = unsafe {
            (
                util::flow_slice(output.flow, output.flow_stride, w, h)?,
                util::optional_slice(output.low, low_len, "output.low")?,
                util::optional_slice(output.initial, low_len, "output.initial")?,
            )
        };
        let mut out = FlowOutput {
            flow,
            stride: output.flow_stride / 4,
            low,
            initial,
        };
        let report = match &reporting {
            // SAFETY: NULL or a writable report (this function's contract).
            Some(r) => unsafe { stream::ReportOut::new(r.report) }?,
            None => None,
        };
        let inner = &mut s.session;
        let result = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            let budget = reporting.as_ref().and_then(|r| r.budget);
            stream::run_with_budget(inner, budget, |inner| {
                inner.run_reported(&image1, &image2, &mut out)
            })
        }));
        match result {
            Ok(r) => {
                let r = r?;
                if let Some(out) = report {
                    out.write(r)?;
                }
                Ok(())
            }
            Err(payload) => {
                let why = util::panic_message(&*payload);
                s.poisoned = Some(why.clone());
                Err(Fail::new(
                    CsflowStatus::Internal,
                    format!("panic in the engine: {why}; the session is now poisoned"),
                ))
            }
        }
    })
}

// ---------------------------------------------------------------------------------------------
// Image files (a convenience for programs without an image library)
// ---------------------------------------------------------------------------------------------

/// Decodes a PNG or JPEG file into packed pixels of the requested format, the same decoding the
/// `csflow` command line uses (so results are bit-identical to it for `CSFLOW_PIXEL_FORMAT_RGB8`).
///
/// @param path NUL-terminated file name.
/// @param pixel_format The `CsflowPixelFormat` to convert to (checked).
/// @param image Receives the decoded image (release with `csflow_image_data_free`); NULL on failure.
/// @return `CSFLOW_STATUS_OK`, `CSFLOW_STATUS_NULL_ARGUMENT`, `CSFLOW_STATUS_INVALID_ARGUMENT`
///         (unknown pixel format), `CSFLOW_STATUS_UNSUPPORTED` (a YUV format: files decode to RGB8,
///         BGR8, RGBA8, BGRA8 or GRAY8), `CSFLOW_STATUS_IO` (cannot read or decode). Thread-safe.
#[no_mangle]
pub unsafe extern "C" fn csflow_image_data_load(
    path: *const c_char,
    pixel_format: i32,
    image: *mut *mut CsflowImageData,
) -> CsflowStatus {
    entry("csflow_image_data_load", || {
        let out = OutPtr::new_nulled(image, "image")?;
        // SAFETY: `path` is NULL or a NUL-terminated string (caller contract); NULL is reported.
        let path = unsafe { cstr_path(path, "path") }?;
        let format = pixel_format_checked(pixel_format)?;
        let data = util::decode_image(&path, format)?;
        out.write(Box::into_raw(Box::new(data)));
        Ok(())
    })
}

/// A descriptor of a decoded image's pixels (packed rows), valid until the image is freed.
///
/// @param image The decoded image.
/// @param view Receives the descriptor, ready for `csflow_session_run`.
/// @return `CSFLOW_STATUS_OK`, `CSFLOW_STATUS_NULL_ARGUMENT`. Thread-safe.
#[no_mangle]
pub unsafe extern "C" fn csflow_image_data_view(
    image: *const CsflowImageData,
    view: *mut CsflowImage,
) -> CsflowStatus {
    entry("csflow_image_data_view", || {
        let out = OutPtr::new(view, "view")?;
        // SAFETY: live image data or NULL (caller contract); NULL is reported.
        let i = unsafe { util::as_ref(image, "image") }?;
        let bpp = pixel_format(i.format as i32, "image")?.bytes_per_pixel();
        out.write(CsflowImage {
            data: i.pixels.as_ptr().cast(),
            stride: i.width as usize * bpp,
            width: i.width,
            height: i.height,
            pixel_format: i.format as i32,
        });
        Ok(())
    })
}

/// Releases a decoded image.
///
/// @param image From `csflow_image_data_load`, or NULL (nothing happens). Views of it become invalid.
#[no_mangle]
pub unsafe extern "C" fn csflow_image_data_free(image: *mut CsflowImageData) {
    if !image.is_null() {
        // SAFETY: `image` came from Box::into_raw in csflow_image_data_load, released once.
        let _ = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            // SAFETY: `image` came from Box::into_raw in csflow_image_data_load and is released once (caller
            // contract).
            drop(unsafe { Box::from_raw(image) })
        }));
    }
}

/// Rust-only hooks for the test-suite; not part of the C API.
#[doc(hidden)]
pub mod testing {
    use super::CsflowSession;

    /// Makes the next run of `session` panic on its engine worker, as a csflow bug would (to test
    /// poisoning).
    ///
    /// # Safety
    /// `session` must be a live session.
    pub unsafe fn panic_on_next_run(session: *const CsflowSession) {
        // SAFETY: a live session (the caller's promise); `enter` gives exclusive access or nothing.
        if let Some(s) = unsafe { session.as_ref() } {
            if let Ok(mut state) = s.enter() {
                crate::testing::panic_on_next_run(&mut state.session);
            }
        }
    }

    /// Holds `session` busy, as a call running on another thread would, until the guard is dropped.
    ///
    /// # Safety
    /// `session` must be a live session that outlives the guard.
    pub unsafe fn hold_busy(session: *const CsflowSession) -> Option<impl Drop> {
        // SAFETY: as above.
        unsafe { session.as_ref() }?.enter().ok()
    }
}

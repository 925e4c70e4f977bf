//! Plumbing of the C ABI: the entry-point wrapper (panic catching, thread-local error message),
//! checked conversions of C pointers and versioned structs.

use super::{
    CsflowImage, CsflowImageData, CsflowPixelFormat, CsflowPlanarImage, CsflowStatus,
    CSFLOW_PLANAR_IMAGE_SIZE_V1,
};
use crate::{Error, Image, PixelFormat, Plane};
use std::cell::{RefCell, UnsafeCell};
use std::ffi::{c_char, CStr};
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};

/// A handle's state that one thread at a time may use: a call that finds another thread inside gets
/// `CSFLOW_STATUS_BUSY` instead of a second `&mut` to the state (which would be undefined behaviour).
pub struct Guarded<T> {
    busy: AtomicBool,
    state: UnsafeCell<T>,
}

// SAFETY: `state` is only reached through `enter`, whose atomic flag admits one thread at a time;
// `T: Send` is what handing the state from one thread to the next needs.
unsafe impl<T: Send> Sync for Guarded<T> {}

/// Exclusive access to a guarded state for the duration of one call.
pub struct Entered<'a, T>(&'a Guarded<T>);

impl<T> Guarded<T> {
    pub fn new(state: T) -> Guarded<T> {
        Guarded {
            busy: AtomicBool::new(false),
            state: UnsafeCell::new(state),
        }
    }

    /// The state, or BUSY naming the handle (`what`) when another thread is inside.
    pub fn enter(&self, what: &str) -> Result<Entered<'_, T>, Fail> {
        self.busy
            .compare_exchange(false, true, Ordering::Acquire, Ordering::Relaxed)
            .map(|_| Entered(self))
            .map_err(|_| {
                Fail::new(
                    CsflowStatus::Busy,
                    format!(
                        "another thread is using this {what} (a {what} is one thread at a time)"
                    ),
                )
            })
    }
}

impl<T> std::ops::Deref for Entered<'_, T> {
    type Target = T;
    fn deref(&self) -> &T {
        // SAFETY: the busy flag this guard holds admits no other access to `state`.
        unsafe { &*self.0.state.get() }
    }
}

impl<T> std::ops::DerefMut for Entered<'_, T> {
    fn deref_mut(&mut self) -> &mut T {
        // SAFETY: as in `deref`; `&mut self` makes this the only reference made through the guard.
        unsafe { &mut *self.0.state.get() }
    }
}

impl<T> Drop for Entered<'_, T> {
    fn drop(&mut self) {
        self.0.busy.store(false, Ordering::Release);
    }
}

/// Largest `struct_size` accepted from a caller: anything above is taken for garbage.
pub(crate) const MAX_STRUCT_SIZE: usize = 4096;

/// A failed call: the status to return and what went wrong.
pub struct Fail {
    pub status: CsflowStatus,
    pub message: String,
}

impl Fail {
    pub fn new(status: CsflowStatus, message: impl Into<String>) -> Fail {
        Fail {
            status,
            message: message.into(),
        }
    }
}

impl From<Error> for Fail {
    fn from(e: Error) -> Fail {
        let status = match &e {
            Error::InvalidArgument(_) => CsflowStatus::InvalidArgument,
            Error::Unsupported(_) => CsflowStatus::Unsupported,
            Error::ModelFormat(_) => CsflowStatus::ModelFormat,
            Error::Io(_) => CsflowStatus::Io,
            Error::SizeExceedsPlan(_) => CsflowStatus::SizeExceedsPlan,
            Error::OutOfMemory(_) => CsflowStatus::OutOfMemory,
            Error::Internal(_) => CsflowStatus::Internal,
            Error::Cancelled(_) => CsflowStatus::Cancelled,
            Error::SessionPoisoned(_) => CsflowStatus::SessionPoisoned,
        };
        Fail::new(status, e.message())
    }
}

pub mod fail {
    use super::{CsflowStatus, Fail};

    pub fn invalid(message: impl Into<String>) -> Fail {
        Fail::new(CsflowStatus::InvalidArgument, message)
    }

    pub fn null(what: &str) -> Fail {
        Fail::new(CsflowStatus::NullArgument, format!("`{what}` is NULL"))
    }
}

thread_local! {
    static LAST_ERROR: RefCell<String> = const { RefCell::new(String::new()) };
}

fn set_last_error(message: String) {
    let _ = LAST_ERROR.try_with(|e| *e.borrow_mut() = message);
}

pub fn panic_message(payload: &(dyn std::any::Any + Send)) -> String {
    if let Some(s) = payload.downcast_ref::<&str>() {
        s.to_string()
    } else if let Some(s) = payload.downcast_ref::<String>() {
        s.clone()
    } else {
        "a panic without a message".to_string()
    }
}

/// Runs the body of the entry point `name`: catches panics, records the message of a failure for
/// the calling thread (or clears it on success) and turns the outcome into a status.
pub fn entry(name: &'static str, body: impl FnOnce() -> Result<(), Fail>) -> CsflowStatus {
    let outcome =
        std::panic::catch_unwind(std::panic::AssertUnwindSafe(body)).unwrap_or_else(|payload| {
            Err(Fail::new(
                CsflowStatus::Internal,
                format!("panic: {}", panic_message(&*payload)),
            ))
        });
    match outcome {
        Ok(()) => {
            set_last_error(String::new());
            CsflowStatus::Ok
        }
        Err(f) => {
            // SAFETY: csflow_status_str returns a static NUL-terminated string.
            let kind = unsafe { CStr::from_ptr(super::csflow_status_str(f.status as i32)) };
            set_last_error(format!("{name}: {}: {}", kind.to_string_lossy(), f.message));
            f.status
        }
    }
}

pub unsafe fn copy_last_error(
    buffer: *mut c_char,
    size: usize,
    needed: *mut usize,
) -> CsflowStatus {
    let copied = std::panic::catch_unwind(|| {
        if buffer.is_null() && size > 0 {
            return CsflowStatus::NullArgument;
        }
        let _ = LAST_ERROR.try_with(|e| {
            let e = e.borrow();
            let bytes = e.as_bytes();
            if !needed.is_null() {
                // SAFETY: non-NULL `needed` points to a writable size_t (caller contract).
                unsafe { needed.write(bytes.len() + 1) };
            }
            if size > 0 {
                let n = bytes.len().min(size - 1);
                // SAFETY: `buffer` holds `size` > n bytes (caller contract).
                unsafe {
                    std::ptr::copy_nonoverlapping(bytes.as_ptr(), buffer.cast::<u8>(), n);
                    buffer.add(n).write(0);
                }
            }
        });
        CsflowStatus::Ok
    });
    copied.unwrap_or(CsflowStatus::Internal)
}

/// A checked, non-NULL out-parameter.
pub struct OutPtr<T>(*mut T);

impl<T> OutPtr<T> {
    pub fn new(ptr: *mut T, what: &str) -> Result<OutPtr<T>, Fail> {
        if ptr.is_null() {
            Err(fail::null(what))
        } else {
            Ok(OutPtr(ptr))
        }
    }

    pub fn write(self, value: T) {
        // SAFETY: non-NULL (checked) and writable (caller contract); T is Copy-like C data or a
        // pointer, so nothing is dropped.
        unsafe { self.0.write(value) }
    }
}

impl<T> OutPtr<*mut T> {
    /// Checks the handle out-parameter and sets it to NULL, so that it is NULL on every failure.
    pub fn new_nulled(ptr: *mut *mut T, what: &str) -> Result<OutPtr<*mut T>, Fail> {
        let out = OutPtr::new(ptr, what)?;
        // SAFETY: as in `write`.
        unsafe { ptr.write(std::ptr::null_mut()) };
        Ok(out)
    }
}

pub unsafe fn as_ref<'a, T>(ptr: *const T, what: &str) -> Result<&'a T, Fail> {
    // SAFETY: a non-NULL handle is live (caller contract).
    unsafe { ptr.as_ref() }.ok_or_else(|| fail::null(what))
}

unsafe fn struct_size_of<T>(ptr: *const T, what: &str, min: usize) -> Result<usize, Fail> {
    if ptr.is_null() {
        return Err(fail::null(what));
    }
    // SAFETY: every versioned struct starts with its size_t struct_size (caller contract).
    let size = unsafe { ptr.cast::<usize>().read() };
    if size < min {
        return Err(fail::invalid(format!(
            "{what}->struct_size is {size}, smaller than the {min} bytes of the first version: set it to sizeof the struct (or use the *_default function)"
        )));
    }
    if size > MAX_STRUCT_SIZE {
        return Err(fail::invalid(format!(
            "{what}->struct_size is {size}, larger than {MAX_STRUCT_SIZE}: not a size of this struct (uninitialised?)"
        )));
    }
    Ok(size)
}

/// Reads a versioned struct whose caller-side size is its first field. Versions from an older header
/// (at least `min` bytes) get `default` for the fields they lack; a newer header's struct is
/// accepted when the bytes this library does not know are all zero.
pub unsafe fn read_versioned<T: Copy>(
    ptr: *const T,
    what: &str,
    min: usize,
    default: T,
) -> Result<T, Fail> {
    // SAFETY: `ptr` is NULL or points to a versioned struct of at least its `struct_size` (caller
    // contract), which struct_size_of checks before reading further.
    let size = unsafe { struct_size_of(ptr, what, min)? };
    let known = std::mem::size_of::<T>();
    if size > known {
        // SAFETY: the caller's struct has `size` readable bytes.
        let tail = unsafe { std::slice::from_raw_parts(ptr.cast::<u8>().add(known), size - known) };
        if let Some(i) = tail.iter().position(|&b| b != 0) {
            return Err(Fail::new(
                CsflowStatus::Unsupported,
                format!(
                    "{what}->struct_size is {size} but this csflow {} knows {known} bytes, and byte {} beyond them is not zero: a field from a newer header is set",
                    env!("CARGO_PKG_VERSION"),
                    known + i
                ),
            ));
        }
    }
    let mut value = default;
    // SAFETY: copies min(size, known) bytes of plain C data (no padding invariants, no references).
    unsafe {
        std::ptr::copy_nonoverlapping(
            ptr.cast::<u8>(),
            (&mut value as *mut T).cast::<u8>(),
            size.min(known),
        )
    };
    Ok(value)
}

/// Writes a versioned out-struct: keeps the caller's `struct_size`, fills the fields both sides
/// know and zeroes the bytes beyond them up to `struct_size`.
pub unsafe fn write_versioned<T: Copy>(
    ptr: *mut T,
    what: &str,
    min: usize,
    value: T,
) -> Result<(), Fail> {
    // SAFETY: `ptr` is NULL or points to a versioned struct of at least its `struct_size` (caller
    // contract), which struct_size_of checks before reading further.
    let size = unsafe { struct_size_of(ptr, what, min)? };
    let known = std::mem::size_of::<T>();
    let head = std::mem::size_of::<usize>();
    // SAFETY: the caller's struct has `size` writable bytes; `value` is plain C data.
    unsafe {
        let dst = ptr.cast::<u8>();
        let src = (&value as *const T).cast::<u8>();
        std::ptr::copy_nonoverlapping(src.add(head), dst.add(head), size.min(known) - head);
        if size > known {
            std::ptr::write_bytes(dst.add(known), 0, size - known);
        }
    }
    Ok(())
}

pub unsafe fn cstr_path(ptr: *const c_char, what: &str) -> Result<PathBuf, Fail> {
    if ptr.is_null() {
        return Err(fail::null(what));
    }
    // SAFETY: a non-NULL path is NUL-terminated (caller contract).
    let bytes = unsafe { CStr::from_ptr(ptr) }.to_bytes();
    #[cfg(unix)]
    {
        use std::os::unix::ffi::OsStrExt;
        Ok(PathBuf::from(std::ffi::OsStr::from_bytes(bytes)))
    }
    #[cfg(not(unix))]
    {
        std::str::from_utf8(bytes)
            .map(PathBuf::from)
            .map_err(|_| fail::invalid(format!("{what} is not UTF-8")))
    }
}

/// One plane of a frame descriptor from C, checked enough to build its slice.
#[derive(Clone, Copy)]
struct PlaneIn {
    data: *const u8,
    len: usize,
    stride: usize,
}

/// A frame descriptor from C (`CsflowImage` or `CsflowPlanarImage`), checked enough to build its
/// slices.
pub struct ImageIn {
    planes: [PlaneIn; 3],
    /// A `CsflowImage`: all planes in one buffer (`planes[0]`).
    contiguous: bool,
    pub width: usize,
    pub height: usize,
    format: PixelFormat,
}

fn size_checked(what: &str, format: PixelFormat, width: u32, height: u32) -> Result<(), Fail> {
    if width == 0 || height == 0 {
        return Err(fail::invalid(format!(
            "{what} is {width}x{height}: width and height must be positive"
        )));
    }
    crate::yuv::check_size(format, width as usize, height as usize)
        .map_err(|e| fail::invalid(format!("{what}: {}", e.message())))
}

/// Bytes of `rows` rows of `row` bytes, `stride` apart, or why they cannot be a buffer.
fn plane_len(what: &str, row: usize, rows: usize, stride: usize) -> Result<usize, Fail> {
    if stride < row {
        return Err(fail::invalid(format!(
            "{what} stride {stride} is less than a row of {row} bytes"
        )));
    }
    (rows - 1)
        .checked_mul(stride)
        .and_then(|n| n.checked_add(row))
        .filter(|&n| n <= isize::MAX as usize)
        .ok_or_else(|| fail::invalid(format!("{what}: {rows} rows of stride {stride} overflow")))
}

/// Implemented by the C frame descriptors `csflow_session_run*` accept.
pub trait FrameDesc {
    /// Checks a descriptor (`what` names it in messages).
    unsafe fn read(ptr: *const Self, what: &str) -> Result<ImageIn, Fail>;
}

impl FrameDesc for CsflowImage {
    unsafe fn read(ptr: *const CsflowImage, what: &str) -> Result<ImageIn, Fail> {
        // SAFETY: non-NULL descriptors are readable (caller contract).
        let d = unsafe { ptr.as_ref() }.ok_or_else(|| fail::null(what))?;
        let format = super::pixel_format(d.pixel_format, what)?;
        if d.data.is_null() {
            return Err(fail::null(&format!("{what}->data")));
        }
        size_checked(what, format, d.width, d.height)?;
        let (width, height) = (d.width as usize, d.height as usize);
        let row = width * format.bytes_per_pixel();
        if d.stride < row {
            return Err(fail::invalid(format!(
                "{what}->stride {} is less than a row of {width} {format:?} pixels ({row} bytes)",
                d.stride
            )));
        }
        // Planar formats: the chroma rows follow the luma rows (see `yuv::contiguous_chroma`).
        let chroma = match format {
            PixelFormat::Nv12 | PixelFormat::Nv21 => Some((width, height / 2, d.stride)),
            PixelFormat::I420 => Some((width / 2, height, d.stride / 2)),
            _ => None,
        };
        let len = match chroma {
            None => plane_len(what, row, height, d.stride)?,
            Some((chroma_row, chroma_rows, chroma_stride)) => height
                .checked_mul(d.stride)
                .and_then(|y| {
                    y.checked_add(plane_len(what, chroma_row, chroma_rows, chroma_stride).ok()?)
                })
                .filter(|&n| n <= isize::MAX as usize)
                .ok_or_else(|| {
                    fail::invalid(format!(
                        "{what}: {height} rows of stride {} and their chroma overflow",
                        d.stride
                    ))
                })?,
        };
        let plane = PlaneIn {
            data: d.data.cast(),
            len,
            stride: d.stride,
        };
        Ok(ImageIn {
            planes: [plane; 3],
            contiguous: true,
            width,
            height,
            format,
        })
    }
}

impl FrameDesc for CsflowPlanarImage {
    unsafe fn read(ptr: *const CsflowPlanarImage, what: &str) -> Result<ImageIn, Fail> {
        let empty = CsflowPlanarImage {
            struct_size: 0,
            width: 0,
            height: 0,
            pixel_format: 0,
            reserved: 0,
            planes: [std::ptr::null(); 3],
            strides: [0; 3],
        };
        // SAFETY: `ptr` is NULL or a versioned descriptor of at least its `struct_size` (caller
        // contract), which read_versioned checks before reading further.
        let d = unsafe { read_versioned(ptr, what, CSFLOW_PLANAR_IMAGE_SIZE_V1, empty)? };
        let format = super::pixel_format(d.pixel_format, what)?;
        if d.reserved != 0 {
            return Err(fail::invalid(format!(
                "{what}->reserved is {}, it must be 0",
                d.reserved
            )));
        }
        size_checked(what, format, d.width, d.height)?;
        let (width, height) = (d.width as usize, d.height as usize);
        let shapes = crate::yuv::plane_shapes(format, width, height);
        let mut planes = [PlaneIn {
            data: std::ptr::null(),
            len: 0,
            stride: 0,
        }; 3];
        for (i, (plane, shape)) in planes.iter_mut().zip(shapes).enumerate() {
            let (data, stride) = (d.planes[i], d.strides[i]);
            match shape {
                None if data.is_null() && stride == 0 => {}
                None => {
                    return Err(fail::invalid(format!(
                        "{what}->planes[{i}] is {data:?} with stride {stride}: a {format:?} frame has {} plane(s), unused ones must be NULL with stride 0",
                        format.planes()
                    )))
                }
                Some(_) if data.is_null() => return Err(fail::null(&format!("{what}->planes[{i}]"))),
                Some((row, rows)) => {
                    let len = plane_len(&format!("{what}->strides[{i}]:"), row, rows, stride)?;
                    *plane = PlaneIn {
                        data: data.cast(),
                        len,
                        stride,
                    };
                }
            }
        }
        Ok(ImageIn {
            planes,
            contiguous: false,
            width,
            height,
            format,
        })
    }
}

impl ImageIn {
    pub fn image(&self) -> Result<Image<'static>, Fail> {
        // SAFETY: the caller guarantees each plane's bytes readable for the call; the 'static
        // lifetime does not escape the entry point.
        let slice = |p: &PlaneIn| unsafe { std::slice::from_raw_parts(p.data, p.len) };
        let [p0, p1, p2] = &self.planes;
        Ok(if self.contiguous {
            Image::new(slice(p0), self.width, self.height, p0.stride, self.format)?
        } else {
            let planes = [p0, p1, p2].map(|p| Plane {
                data: if p.data.is_null() { &[] } else { slice(p) },
                stride: p.stride,
            });
            Image::from_planes(
                &planes[..self.format.planes()],
                self.width,
                self.height,
                self.format,
            )?
        })
    }
}

pub unsafe fn flow_slice(
    ptr: *mut f32,
    stride: usize,
    width: usize,
    height: usize,
) -> Result<&'static mut [f32], Fail> {
    if ptr.is_null() {
        return Err(fail::null("flow"));
    }
    if !stride.is_multiple_of(4) {
        return Err(fail::invalid(format!(
            "flow_stride {stride} bytes is not a multiple of sizeof(float) = 4"
        )));
    }
    if stride < 8 * width {
        return Err(fail::invalid(format!(
            "flow_stride {stride} bytes is less than a row of {width} (u, v) float pairs ({} bytes)",
            8 * width
        )));
    }
    if !(ptr as usize).is_multiple_of(std::mem::align_of::<f32>()) {
        return Err(fail::invalid(format!(
            "flow buffer {ptr:?} is not 4-byte aligned"
        )));
    }
    let len = (height - 1)
        .checked_mul(stride / 4)
        .and_then(|n| n.checked_add(2 * width))
        .filter(|&n| n <= isize::MAX as usize / 4)
        .ok_or_else(|| fail::invalid(format!("{height} flow rows of {stride} bytes overflow")))?;
    // SAFETY: the caller guarantees this many writable floats, not aliasing the frames.
    Ok(unsafe { std::slice::from_raw_parts_mut(ptr, len) })
}

pub unsafe fn optional_slice(
    ptr: *mut f32,
    len: usize,
    what: &str,
) -> Result<Option<&'static mut [f32]>, Fail> {
    if ptr.is_null() {
        return Ok(None);
    }
    if !(ptr as usize).is_multiple_of(std::mem::align_of::<f32>()) {
        return Err(fail::invalid(format!(
            "{what} buffer {ptr:?} is not 4-byte aligned"
        )));
    }
    // SAFETY: the caller guarantees the 1/8 grid's floats writable, not aliasing anything else.
    Ok(Some(unsafe { std::slice::from_raw_parts_mut(ptr, len) }))
}

pub fn decode_image(path: &std::path::Path, format: PixelFormat) -> Result<CsflowImageData, Fail> {
    let img = crate::image_file::open(path).map_err(Fail::from)?;
    let (width, height) = (img.width(), img.height());
    let swap = |mut px: Vec<u8>, n: usize| {
        px.chunks_exact_mut(n).for_each(|p| p.swap(0, 2));
        px
    };
    let (pixels, cformat) = match format {
        PixelFormat::Rgb8 => (img.to_rgb8().into_raw(), CsflowPixelFormat::Rgb8),
        PixelFormat::Bgr8 => (swap(img.to_rgb8().into_raw(), 3), CsflowPixelFormat::Bgr8),
        PixelFormat::Rgba8 => (img.to_rgba8().into_raw(), CsflowPixelFormat::Rgba8),
        PixelFormat::Bgra8 => (swap(img.to_rgba8().into_raw(), 4), CsflowPixelFormat::Bgra8),
        PixelFormat::Gray8 => (img.to_luma8().into_raw(), CsflowPixelFormat::Gray8),
        yuv => {
            return Err(Fail::new(
                CsflowStatus::Unsupported,
                format!("image files decode to RGB8, BGR8, RGBA8, BGRA8 or GRAY8, not {yuv:?}"),
            ))
        }
    };
    Ok(CsflowImageData {
        pixels,
        width,
        height,
        format: cformat,
    })
}

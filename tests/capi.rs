//! The C ABI called directly from Rust: bad input of every kind gives its documented status and a
//! message naming the problem; results equal the safe Rust API's; two threads with their own sessions
//! on one shared model give bit-identical flow to a single thread.
//!
//! Frames are a 200x160 crop of examples/frame1.png / frame2.png (taken through the descriptor's
//! stride), so that each run is short.

use csflow::capi::*;
use std::ffi::{c_char, c_void, CStr, CString};
use std::ptr;

const W: u32 = 200;
const H: u32 = 160;

fn repo(path: &str) -> String {
    format!("{}/{path}", env!("CARGO_MANIFEST_DIR"))
}

fn last_error() -> String {
    let mut buf = [0 as c_char; 2048];
    let mut needed = 0usize;
    let st = unsafe { csflow_last_error(buf.as_mut_ptr(), buf.len(), &mut needed) };
    assert_eq!(st, CsflowStatus::Ok);
    unsafe { CStr::from_ptr(buf.as_ptr()) }
        .to_string_lossy()
        .into_owned()
}

/// Asserts `status == want` and that the thread's message contains every needle.
#[track_caller]
fn expect(status: CsflowStatus, want: CsflowStatus, needles: &[&str]) {
    let msg = last_error();
    assert_eq!(status, want, "message: {msg}");
    for n in needles {
        assert!(msg.contains(n), "message {msg:?} does not mention {n:?}");
    }
}

struct Model(*mut CsflowModel);
impl Drop for Model {
    fn drop(&mut self) {
        unsafe { csflow_model_free(self.0) }
    }
}
unsafe impl Send for Model {}
unsafe impl Sync for Model {}

fn bundled() -> Model {
    let mut m = ptr::null_mut();
    assert_eq!(
        unsafe { csflow_model_load_bundled(&mut m) },
        CsflowStatus::Ok
    );
    assert!(!m.is_null());
    Model(m)
}

struct Session(*mut CsflowSession);
impl Drop for Session {
    fn drop(&mut self) {
        unsafe { csflow_session_free(self.0) }
    }
}

fn options() -> CsflowSessionOptions {
    let mut o = std::mem::MaybeUninit::<CsflowSessionOptions>::uninit();
    assert_eq!(
        unsafe { csflow_session_options_default(o.as_mut_ptr()) },
        CsflowStatus::Ok
    );
    let mut o = unsafe { o.assume_init() };
    o.max_width = W;
    o.max_height = H;
    o.threads = 2;
    o
}

fn session(model: &Model, o: &CsflowSessionOptions) -> Session {
    let mut s = ptr::null_mut();
    let st = unsafe { csflow_session_create(model.0, o, &mut s) };
    assert_eq!(st, CsflowStatus::Ok, "{}", last_error());
    Session(s)
}

struct Frame(*mut CsflowImageData);
impl Drop for Frame {
    fn drop(&mut self) {
        unsafe { csflow_image_data_free(self.0) }
    }
}

fn load(name: &str, format: CsflowPixelFormat) -> Frame {
    let path = CString::new(repo(name)).unwrap();
    let mut img = ptr::null_mut();
    let st = unsafe { csflow_image_data_load(path.as_ptr(), format as i32, &mut img) };
    assert_eq!(st, CsflowStatus::Ok, "{}", last_error());
    Frame(img)
}

fn view(frame: &Frame) -> CsflowImage {
    let mut v = std::mem::MaybeUninit::uninit();
    assert_eq!(
        unsafe { csflow_image_data_view(frame.0, v.as_mut_ptr()) },
        CsflowStatus::Ok
    );
    unsafe { v.assume_init() }
}

/// A `w`x`h` window at (40, 100) of the frame, sharing its rows.
fn crop(full: &CsflowImage, w: u32, h: u32) -> CsflowImage {
    let mut bpp = 0usize;
    assert_eq!(
        unsafe { csflow_pixel_format_size(full.pixel_format, &mut bpp) },
        CsflowStatus::Ok
    );
    let offset = 100 * full.stride + 40 * bpp;
    CsflowImage {
        data: unsafe { full.data.cast::<u8>().add(offset) }.cast(),
        width: w,
        height: h,
        ..*full
    }
}

struct Frames {
    _f: [Frame; 2],
    a: CsflowImage,
    b: CsflowImage,
    full: [CsflowImage; 2],
}

fn frames(format: CsflowPixelFormat) -> Frames {
    let f = [
        load("examples/frame1.png", format),
        load("examples/frame2.png", format),
    ];
    let full = [view(&f[0]), view(&f[1])];
    Frames {
        a: crop(&full[0], W, H),
        b: crop(&full[1], W, H),
        full,
        _f: f,
    }
}

fn run(s: &Session, a: &CsflowImage, b: &CsflowImage) -> Vec<f32> {
    let mut flow = vec![f32::NAN; (W * H * 2) as usize];
    let st = unsafe { csflow_session_run(s.0, a, b, flow.as_mut_ptr(), 8 * W as usize) };
    assert_eq!(st, CsflowStatus::Ok, "{}", last_error());
    flow
}

fn bits(v: &[f32]) -> Vec<u32> {
    v.iter().map(|x| x.to_bits()).collect()
}

#[test]
fn version_abi_and_status_strings() {
    let v = unsafe { CStr::from_ptr(csflow_version()) };
    assert_eq!(v.to_str().unwrap(), env!("CARGO_PKG_VERSION"));
    assert_eq!(csflow_abi_version(), CSFLOW_ABI_VERSION);
    assert_eq!(csflow_check_abi(CSFLOW_ABI_VERSION), CsflowStatus::Ok);
    assert_eq!(last_error(), "");
    expect(
        csflow_check_abi(CSFLOW_ABI_VERSION + 1),
        CsflowStatus::AbiMismatch,
        &["csflow_check_abi", "ABI 2", "ABI 1"],
    );
    let s = |v: i32| {
        unsafe { CStr::from_ptr(csflow_status_str(v)) }
            .to_str()
            .unwrap()
    };
    assert_eq!(s(0), "ok");
    assert_eq!(s(CsflowStatus::SizeExceedsPlan as i32), "size exceeds plan");
    assert_eq!(s(CsflowStatus::SessionPoisoned as i32), "session poisoned");
    for v in 0..=12 {
        assert_ne!(s(v), "unknown status", "{v}");
    }
    assert_eq!(s(CsflowStatus::Busy as i32), "busy");
    assert_eq!(s(CsflowStatus::Cancelled as i32), "cancelled");
    for v in [-1, 13, 1000, i32::MIN] {
        assert_eq!(s(v), "unknown status");
    }
    // Fixed values of the ABI.
    assert_eq!(CsflowStatus::Ok as i32, 0);
    assert_eq!(CsflowStatus::NullArgument as i32, 1);
    assert_eq!(CsflowStatus::InvalidArgument as i32, 2);
    assert_eq!(CsflowStatus::Unsupported as i32, 3);
    assert_eq!(CsflowStatus::ModelFormat as i32, 4);
    assert_eq!(CsflowStatus::Io as i32, 5);
    assert_eq!(CsflowStatus::SizeExceedsPlan as i32, 6);
    assert_eq!(CsflowStatus::OutOfMemory as i32, 7);
    assert_eq!(CsflowStatus::Internal as i32, 8);
    assert_eq!(CsflowStatus::SessionPoisoned as i32, 9);
    assert_eq!(CsflowStatus::AbiMismatch as i32, 10);
    assert_eq!(CsflowStatus::Busy as i32, 11);
    assert_eq!(CsflowStatus::Cancelled as i32, 12);
}

#[test]
fn last_error_truncates_reports_needed_and_is_per_thread() {
    expect(csflow_check_abi(99), CsflowStatus::AbiMismatch, &[]);
    let full = last_error();
    let mut needed = 0usize;
    let mut small = [0x55 as c_char; 10];
    unsafe {
        assert_eq!(
            csflow_last_error(ptr::null_mut(), 0, &mut needed),
            CsflowStatus::Ok
        );
        assert_eq!(needed, full.len() + 1);
        assert_eq!(
            csflow_last_error(small.as_mut_ptr(), small.len(), ptr::null_mut()),
            CsflowStatus::Ok
        );
        assert_eq!(CStr::from_ptr(small.as_ptr()).to_str().unwrap(), &full[..9]);
        assert_eq!(
            csflow_last_error(ptr::null_mut(), 5, &mut needed),
            CsflowStatus::NullArgument
        );
    }
    // Another thread has its own (empty) message; ours is untouched.
    std::thread::spawn(|| assert_eq!(last_error(), ""))
        .join()
        .unwrap();
    assert_eq!(last_error(), full);
    // Success clears it.
    assert_eq!(csflow_check_abi(CSFLOW_ABI_VERSION), CsflowStatus::Ok);
    assert_eq!(last_error(), "");
}

#[test]
fn null_arguments() {
    use CsflowStatus::NullArgument as N;
    let model = bundled();
    let mut m = ptr::dangling_mut::<CsflowModel>(); // must be reset to NULL on failure
    let mut s = ptr::null_mut();
    let o = options();
    let fr = frames(CsflowPixelFormat::Rgb8);
    let mut flow = vec![0f32; (W * H * 2) as usize];
    let mut size = 0usize;
    unsafe {
        expect(
            csflow_model_load_bundled(ptr::null_mut()),
            N,
            &["`model` is NULL"],
        );
        expect(
            csflow_model_load_file(ptr::null(), &mut m),
            N,
            &["csflow_model_load_file", "`path`"],
        );
        assert!(m.is_null(), "out handle not reset on failure");
        expect(
            csflow_model_load_memory(ptr::null(), 10, 0, &mut m),
            N,
            &["`data`"],
        );
        let mut info: CsflowModelInfo = std::mem::zeroed();
        expect(
            csflow_model_get_info(ptr::null(), &mut info),
            N,
            &["`model`"],
        );
        expect(
            csflow_model_get_info(model.0, ptr::null_mut()),
            N,
            &["`info`"],
        );
        expect(
            csflow_session_options_default(ptr::null_mut()),
            N,
            &["`options`"],
        );
        expect(
            csflow_session_arena_size(ptr::null(), &o, &mut size),
            N,
            &["`model`"],
        );
        expect(
            csflow_session_arena_size(model.0, &o, ptr::null_mut()),
            N,
            &["`arena_size`"],
        );
        expect(
            csflow_session_create(ptr::null(), &o, &mut s),
            N,
            &["csflow_session_create", "`model`"],
        );
        expect(
            csflow_session_create(model.0, &o, ptr::null_mut()),
            N,
            &["`session`"],
        );
        let sess = session(&model, &o);
        let f = flow.as_mut_ptr();
        let st = 8 * W as usize;
        expect(
            csflow_session_run(ptr::null_mut(), &fr.a, &fr.b, f, st),
            N,
            &["csflow_session_run", "`session`"],
        );
        expect(
            csflow_session_run(sess.0, ptr::null(), &fr.b, f, st),
            N,
            &["`frame1`"],
        );
        expect(
            csflow_session_run(sess.0, &fr.a, ptr::null(), f, st),
            N,
            &["`frame2`"],
        );
        expect(
            csflow_session_run(sess.0, &fr.a, &fr.b, ptr::null_mut(), st),
            N,
            &["`flow`"],
        );
        let mut no_data = fr.b;
        no_data.data = ptr::null();
        expect(
            csflow_session_run(sess.0, &fr.a, &no_data, f, st),
            N,
            &["`frame2->data`"],
        );
        expect(
            csflow_session_run_ex(sess.0, &fr.a, &fr.b, ptr::null()),
            N,
            &["csflow_session_run_ex", "`output`"],
        );
        let mut si: CsflowSessionInfo = std::mem::zeroed();
        expect(
            csflow_session_get_info(ptr::null(), &mut si),
            N,
            &["`session`"],
        );
        expect(
            csflow_image_data_load(ptr::null(), 0, &mut ptr::null_mut()),
            N,
            &["`path`"],
        );
        let mut v: CsflowImage = std::mem::zeroed();
        expect(csflow_image_data_view(ptr::null(), &mut v), N, &["`image`"]);
        expect(
            csflow_pixel_format_size(0, ptr::null_mut()),
            N,
            &["`bytes_per_pixel`"],
        );
        let mut lw = 0;
        expect(
            csflow_low_res_size(W, H, &mut lw, ptr::null_mut()),
            N,
            &["`low_height`"],
        );
        // Free functions accept NULL.
        csflow_model_free(ptr::null_mut());
        csflow_session_free(ptr::null_mut());
        csflow_image_data_free(ptr::null_mut());
    }
}

/// A newer header's options: this library's struct followed by fields it does not know.
#[repr(C)]
struct NewerOptions {
    known: CsflowSessionOptions,
    unknown: [u64; 2],
}

#[test]
fn struct_size_too_small_or_too_large() {
    use CsflowStatus::*;
    let model = bundled();
    let mut s = ptr::null_mut();
    let mut size = 0usize;
    unsafe {
        for bad in [0usize, 8, CSFLOW_SESSION_OPTIONS_SIZE_V1 - 1] {
            let mut o = options();
            o.struct_size = bad;
            expect(
                csflow_session_create(model.0, &o, &mut s),
                InvalidArgument,
                &["options->struct_size", &format!("is {bad}"), "smaller"],
            );
            expect(
                csflow_session_arena_size(model.0, &o, &mut size),
                InvalidArgument,
                &["struct_size"],
            );
        }
        // Garbage (uninitialised) sizes.
        let mut o = options();
        o.struct_size = 1 << 40;
        expect(
            csflow_session_create(model.0, &o, &mut s),
            InvalidArgument,
            &["struct_size", "larger than 4096"],
        );
        // A newer header with its extra fields left zero is accepted ...
        let mut newer = NewerOptions {
            known: options(),
            unknown: [0; 2],
        };
        newer.known.struct_size = std::mem::size_of::<NewerOptions>();
        let st = csflow_session_create(model.0, &newer.known, &mut s);
        assert_eq!(st, Ok, "{}", last_error());
        csflow_session_free(s);
        // ... but not when one of them is set.
        newer.unknown[1] = 7;
        expect(
            csflow_session_create(model.0, &newer.known, &mut s),
            Unsupported,
            &["struct_size is 112", "knows 96 bytes", "newer header"],
        );
        assert!(s.is_null());
        // Out-structs: too small is rejected, larger gets its unknown tail zeroed.
        let mut info = [0xffu8; 128];
        *(info.as_mut_ptr() as *mut usize) = 16;
        expect(
            csflow_model_get_info(model.0, info.as_mut_ptr().cast()),
            InvalidArgument,
            &["info->struct_size is 16"],
        );
        *(info.as_mut_ptr() as *mut usize) = 100;
        assert_eq!(csflow_model_get_info(model.0, info.as_mut_ptr().cast()), Ok);
        assert!(info[56..100].iter().all(|&b| b == 0));
        assert!(
            info[100..].iter().all(|&b| b == 0xff),
            "wrote past struct_size"
        );
        // Output descriptor.
        let fr = frames(CsflowPixelFormat::Rgb8);
        let sess = session(&model, &options());
        let mut flow = vec![0f32; (W * H * 2) as usize];
        let out = CsflowFlowOutput {
            struct_size: 24,
            flow: flow.as_mut_ptr(),
            flow_stride: 8 * W as usize,
            low: ptr::null_mut(),
            initial: ptr::null_mut(),
        };
        expect(
            csflow_session_run_ex(sess.0, &fr.a, &fr.b, &out),
            InvalidArgument,
            &["output->struct_size is 24"],
        );
    }
}

#[test]
fn unknown_enum_values() {
    use CsflowStatus::*;
    let model = bundled();
    let mut s = ptr::null_mut();
    unsafe {
        for (field, value, needle) in [
            ("precision", 3, "unknown precision value 3"),
            ("precision", -1, "unknown precision value -1"),
            ("pad_mode", 2, "unknown pad_mode value 2"),
            ("max_isa", 5, "unknown max_isa value 5"),
            ("max_isa", i32::MIN, "unknown max_isa value"),
        ] {
            let mut o = options();
            match field {
                "precision" => o.precision = value,
                "pad_mode" => o.pad_mode = value,
                _ => o.max_isa = value,
            }
            expect(
                csflow_session_create(model.0, &o, &mut s),
                InvalidArgument,
                &[needle],
            );
            assert!(s.is_null());
        }
        // The bundled model has every precision; a float-only model has no int8 profile.
        for p in [CsflowPrecision::F16, CsflowPrecision::Int8] {
            let mut o = options();
            o.precision = p as i32;
            expect(csflow_session_create(model.0, &o, &mut s), Ok, &[]);
            csflow_session_free(s);
            s = std::ptr::null_mut();
        }
        for (field, value, needle) in [
            ("yuv_matrix", 2, "unknown yuv_matrix value 2"),
            ("yuv_range", -1, "unknown yuv_range value -1"),
            ("sched_policy", 4, "unknown sched_policy value 4"),
            ("encoder_bands", 2, "unknown encoder_bands value 2"),
            ("reserved_v3", 1, "options.reserved_v3 is 1, it must be 0"),
            (
                "sched_priority",
                5,
                "sched_priority is 5 with CSFLOW_SCHED_POLICY_INHERIT",
            ),
        ] {
            let mut o = options();
            match field {
                "yuv_matrix" => o.yuv_matrix = value,
                "yuv_range" => o.yuv_range = value,
                "sched_policy" => o.sched_policy = value,
                "encoder_bands" => o.encoder_bands = value,
                "reserved_v3" => o.reserved_v3 = value as u32,
                _ => o.sched_priority = value,
            }
            expect(
                csflow_session_create(model.0, &o, &mut s),
                InvalidArgument,
                &[needle],
            );
            assert!(s.is_null());
        }
        let mut o = options();
        o.reserved = 1;
        expect(
            csflow_session_create(model.0, &o, &mut s),
            InvalidArgument,
            &["reserved"],
        );
        // Pixel formats.
        let fr = frames(CsflowPixelFormat::Rgb8);
        let sess = session(&model, &options());
        let mut flow = vec![0f32; (W * H * 2) as usize];
        for bad in [10, -3, 0x7fff_ffff] {
            let mut b = fr.b;
            b.pixel_format = bad;
            expect(
                csflow_session_run(sess.0, &fr.a, &b, flow.as_mut_ptr(), 8 * W as usize),
                InvalidArgument,
                &["frame2", &format!("unknown pixel_format value {bad}")],
            );
        }
        let path = CString::new(repo("examples/frame1.png")).unwrap();
        let mut img = ptr::null_mut();
        expect(
            csflow_image_data_load(path.as_ptr(), 10, &mut img),
            InvalidArgument,
            &["pixel_format value 10"],
        );
        expect(
            csflow_image_data_load(path.as_ptr(), CsflowPixelFormat::Nv12 as i32, &mut img),
            Unsupported,
            &["decode to RGB8", "not Nv12"],
        );
        let mut bpp = 0;
        expect(
            csflow_pixel_format_size(-1, &mut bpp),
            InvalidArgument,
            &["pixel_format value -1"],
        );
        expect(
            csflow_model_load_memory([0u8; 4].as_ptr().cast(), 4, 2, &mut ptr::null_mut()),
            InvalidArgument,
            &["flags value 2"],
        );
    }
}

#[test]
fn frame_sizes_strides_and_buffers() {
    use CsflowStatus::*;
    let model = bundled();
    let fr = frames(CsflowPixelFormat::Rgb8);
    let sess = session(&model, &options());
    let mut flow = vec![0f32; (436 * 1024 * 2) as usize];
    let f = flow.as_mut_ptr();
    unsafe {
        // Larger than the plan (the whole 1024x436 frame into a 200x160 session).
        expect(
            csflow_session_run(sess.0, &fr.full[0], &fr.full[1], f, 8 * 1024),
            SizeExceedsPlan,
            &[
                "csflow_session_run",
                "size exceeds plan",
                "1024x436",
                "200x160",
            ],
        );
        let wider = crop(&fr.full[1], W + 8, H);
        let wider_a = crop(&fr.full[0], W + 8, H);
        expect(
            csflow_session_run(sess.0, &wider_a, &wider, f, 8 * 208),
            SizeExceedsPlan,
            &["208x160"],
        );
        // Frames of different sizes.
        let b = crop(&fr.full[1], W, H - 1);
        expect(
            csflow_session_run(sess.0, &fr.a, &b, f, 8 * W as usize),
            InvalidArgument,
            &["frames differ in size", "200x160 and 200x159"],
        );
        // Too small for the network.
        let (a, b) = (crop(&fr.full[0], 100, 120), crop(&fr.full[1], 100, 120));
        expect(
            csflow_session_run(sess.0, &a, &b, f, 800),
            InvalidArgument,
            &["100x120 is too small"],
        );
        // Zero size, short stride.
        let mut z = fr.a;
        z.width = 0;
        expect(
            csflow_session_run(sess.0, &z, &fr.b, f, 0),
            InvalidArgument,
            &["frame1 is 0x160"],
        );
        let mut short = fr.a;
        short.stride = 3 * W as usize - 1;
        expect(
            csflow_session_run(sess.0, &short, &fr.b, f, 8 * W as usize),
            InvalidArgument,
            &["frame1->stride 599"],
        );
        // Output stride: bytes, multiple of 4, at least a row.
        expect(
            csflow_session_run(sess.0, &fr.a, &fr.b, f, 8 * W as usize + 2),
            InvalidArgument,
            &["flow_stride 1602", "multiple"],
        );
        expect(
            csflow_session_run(sess.0, &fr.a, &fr.b, f, 8 * W as usize - 8),
            InvalidArgument,
            &["flow_stride 1592", "1600 bytes"],
        );
        // Misaligned output.
        let odd = (f as *mut u8).add(1).cast::<f32>();
        expect(
            csflow_session_run(sess.0, &fr.a, &fr.b, odd, 8 * W as usize),
            InvalidArgument,
            &["not 4-byte aligned"],
        );
        // Max size zero.
        let mut o = options();
        o.max_width = 0;
        let mut s = ptr::null_mut();
        expect(
            csflow_session_create(model.0, &o, &mut s),
            InvalidArgument,
            &["max size 0x160"],
        );
        // And after all this, the session still works.
        assert_eq!(
            csflow_session_run(sess.0, &fr.a, &fr.b, f, 8 * W as usize),
            Ok
        );
        let mut lw = 0;
        let mut lh = 0;
        expect(
            csflow_low_res_size(0, 5, &mut lw, &mut lh),
            InvalidArgument,
            &["0x5"],
        );
        assert_eq!(csflow_low_res_size(1024, 436, &mut lw, &mut lh), Ok);
        assert_eq!((lw, lh), (128, 55));
    }
}

#[test]
fn corrupt_models() {
    use CsflowStatus::*;
    let good = std::fs::read(repo("models/csflow-default.safetensors")).unwrap();
    let load = |bytes: &[u8], flags: u32| {
        let mut m = ptr::dangling_mut::<CsflowModel>();
        let st =
            unsafe { csflow_model_load_memory(bytes.as_ptr().cast(), bytes.len(), flags, &mut m) };
        if st != Ok {
            assert!(m.is_null());
        } else {
            unsafe { csflow_model_free(m) };
        }
        st
    };
    assert_eq!(load(&good, 0), Ok, "{}", last_error());
    assert_eq!(load(&good, CsflowModelMemoryFlags::Borrow as u32), Ok);
    expect(
        load(&[], 0),
        ModelFormat,
        &["csflow_model_load_memory", "model format"],
    );
    expect(load(&good[..good.len() / 2], 0), ModelFormat, &[]);
    let mut garbage = good.clone();
    garbage[..64].iter_mut().for_each(|b| *b = 0xa5);
    expect(load(&garbage, 1), ModelFormat, &[]);
    expect(load(b"not a model at all, just text", 0), ModelFormat, &[]);
    // Files.
    let mut m = ptr::null_mut();
    let missing = CString::new(repo("models/no-such-model.safetensors")).unwrap();
    expect(
        unsafe { csflow_model_load_file(missing.as_ptr(), &mut m) },
        Io,
        &["no-such-model.safetensors"],
    );
    let not_model = CString::new(repo("examples/frame1.png")).unwrap();
    expect(
        unsafe { csflow_model_load_file(not_model.as_ptr(), &mut m) },
        ModelFormat,
        &[],
    );
    let file = CString::new(repo("models/csflow-default.safetensors")).unwrap();
    assert_eq!(unsafe { csflow_model_load_file(file.as_ptr(), &mut m) }, Ok);
    unsafe { csflow_model_free(m) };
    let missing_png = CString::new(repo("examples/none.png")).unwrap();
    let mut img = ptr::null_mut();
    expect(
        unsafe { csflow_image_data_load(missing_png.as_ptr(), 0, &mut img) },
        Io,
        &["none.png"],
    );
}

#[test]
fn model_and_session_info() {
    let model = bundled();
    let mut info: CsflowModelInfo = unsafe { std::mem::zeroed() };
    info.struct_size = std::mem::size_of::<CsflowModelInfo>();
    assert_eq!(
        unsafe { csflow_model_get_info(model.0, &mut info) },
        CsflowStatus::Ok
    );
    assert_eq!(info.struct_size, 56);
    assert_eq!(info.format_version, csflow::FORMAT_VERSION);
    assert_eq!(info.default_iterations, 12);
    let all = [
        CsflowPrecision::F32,
        CsflowPrecision::F16,
        CsflowPrecision::Int8,
    ];
    assert_eq!(
        info.precisions,
        all.iter().fold(0, |m, p| m | 1 << *p as u32)
    );
    let arch = unsafe { CStr::from_ptr(info.architecture.as_ptr()) };
    assert_eq!(arch.to_str().unwrap(), "csflow");

    let mut o = options();
    o.iterations = 3;
    o.max_isa = CsflowIsa::Scalar as i32;
    o.pad_mode = CsflowPadMode::Kitti as i32;
    let s = session(&model, &o);
    let mut si: CsflowSessionInfo = unsafe { std::mem::zeroed() };
    si.struct_size = std::mem::size_of::<CsflowSessionInfo>();
    assert_eq!(
        unsafe { csflow_session_get_info(s.0, &mut si) },
        CsflowStatus::Ok
    );
    assert_eq!((si.max_width, si.max_height, si.iterations), (W, H, 3));
    assert_eq!(si.isa, CsflowIsa::Scalar as i32);
    assert_eq!(si.pad_mode, CsflowPadMode::Kitti as i32);
    assert_eq!(si.precision, CsflowPrecision::F32 as i32);
    let mut need = 0usize;
    assert_eq!(
        unsafe { csflow_session_arena_size(model.0, &o, &mut need) },
        CsflowStatus::Ok
    );
    assert_eq!(si.arena_size, need);
    let rust = csflow::SessionOptions {
        max_width: W as usize,
        max_height: H as usize,
        ..Default::default()
    };
    assert_eq!(need, rust.arena_bytes().unwrap());
}

/// Results through the C API equal the safe Rust API's, bit for bit; so do all pixel formats, row
/// strides, caller arenas and output strides.
#[test]
fn results_match_the_rust_api_across_formats_strides_and_arenas() {
    let model = bundled();
    let o = options();
    let rgb = frames(CsflowPixelFormat::Rgb8);
    let sess = session(&model, &o);

    // Reference: the safe API on packed copies of the crop.
    let packed = |img: &CsflowImage| -> Vec<u8> {
        (0..H as usize)
            .flat_map(|y| unsafe {
                std::slice::from_raw_parts(
                    img.data.cast::<u8>().add(y * img.stride),
                    3 * W as usize,
                )
            })
            .copied()
            .collect()
    };
    let (pa, pb) = (packed(&rgb.a), packed(&rgb.b));
    let rmodel = csflow::Model::bundled().unwrap();
    let mut rsess = csflow::Session::new(
        &rmodel,
        csflow::SessionOptions {
            max_width: W as usize,
            max_height: H as usize,
            threads: 2,
            ..Default::default()
        },
    )
    .unwrap();
    let ia = csflow::Image::packed(&pa, W as usize, H as usize, csflow::PixelFormat::Rgb8).unwrap();
    let ib = csflow::Image::packed(&pb, W as usize, H as usize, csflow::PixelFormat::Rgb8).unwrap();
    let cells = (2 * W.div_ceil(8) * H.div_ceil(8)) as usize;
    let (mut rflow, mut rlow, mut rinit) = (
        vec![0f32; (W * H * 2) as usize],
        vec![0f32; cells],
        vec![0f32; cells],
    );
    rsess
        .run(
            &ia,
            &ib,
            &mut csflow::FlowOutput {
                flow: &mut rflow,
                stride: 2 * W as usize,
                low: Some(&mut rlow),
                initial: Some(&mut rinit),
            },
        )
        .unwrap();

    let flow = run(&sess, &rgb.a, &rgb.b);
    assert_eq!(bits(&flow), bits(&rflow), "C API vs Rust API");

    // run_ex with the 1/8 outputs and a padded output stride (a cv::Mat ROI, say).
    let stride_f = 2 * W as usize + 6;
    let mut wide = vec![f32::NAN; stride_f * H as usize];
    let (mut low, mut init) = (vec![0f32; cells], vec![0f32; cells]);
    let out = CsflowFlowOutput {
        struct_size: std::mem::size_of::<CsflowFlowOutput>(),
        flow: wide.as_mut_ptr(),
        flow_stride: 4 * stride_f,
        low: low.as_mut_ptr(),
        initial: init.as_mut_ptr(),
    };
    let st = unsafe { csflow_session_run_ex(sess.0, &rgb.a, &rgb.b, &out) };
    assert_eq!(st, CsflowStatus::Ok, "{}", last_error());
    let dense: Vec<f32> = wide
        .chunks(stride_f)
        .flat_map(|r| r[..2 * W as usize].to_vec())
        .collect();
    assert_eq!(bits(&dense), bits(&rflow));
    assert!(
        wide.chunks(stride_f)
            .all(|r| r[2 * W as usize..].iter().all(|v| v.is_nan())),
        "wrote into row padding"
    );
    assert_eq!(bits(&low), bits(&rlow));
    assert_eq!(bits(&init), bits(&rinit));

    // Other pixel formats of the same pixels give the same flow.
    for format in [
        CsflowPixelFormat::Bgr8,
        CsflowPixelFormat::Rgba8,
        CsflowPixelFormat::Bgra8,
    ] {
        let fr = frames(format);
        assert_eq!(bits(&run(&sess, &fr.a, &fr.b)), bits(&rflow), "{format:?}");
    }

    // A caller-owned arena gives the same flow; a misaligned or short one is refused.
    let mut need = 0usize;
    assert_eq!(
        unsafe { csflow_session_arena_size(model.0, &o, &mut need) },
        CsflowStatus::Ok
    );
    let layout = std::alloc::Layout::from_size_align(need + 64, CSFLOW_ARENA_ALIGNMENT).unwrap();
    let mem = unsafe { std::alloc::alloc_zeroed(layout) };
    let mut s = ptr::null_mut();
    let mut oa = o;
    oa.arena = unsafe { mem.add(4) }.cast::<c_void>();
    oa.arena_size = need;
    expect(
        unsafe { csflow_session_create(model.0, &oa, &mut s) },
        CsflowStatus::InvalidArgument,
        &["not aligned to 64"],
    );
    oa.arena = mem.cast();
    oa.arena_size = need - 64;
    expect(
        unsafe { csflow_session_create(model.0, &oa, &mut s) },
        CsflowStatus::InvalidArgument,
        &["arena holds"],
    );
    oa.arena = ptr::null_mut();
    expect(
        unsafe { csflow_session_create(model.0, &oa, &mut s) },
        CsflowStatus::InvalidArgument,
        &["give both or neither"],
    );
    oa.arena = mem.cast();
    oa.arena_size = need;
    {
        let arena_sess = session(&model, &oa);
        assert_eq!(
            bits(&run(&arena_sess, &rgb.a, &rgb.b)),
            bits(&rflow),
            "caller arena"
        );
    }
    unsafe { std::alloc::dealloc(mem, layout) };

    // The model may be freed before its sessions.
    let m2 = bundled();
    let s2 = session(&m2, &o);
    drop(m2);
    assert_eq!(
        bits(&run(&s2, &rgb.a, &rgb.b)),
        bits(&rflow),
        "session outliving its model"
    );
}

#[test]
fn two_threads_with_own_sessions_on_one_model_are_bit_identical_to_one_thread() {
    let model = bundled();
    let fr = frames(CsflowPixelFormat::Rgb8);
    let o = options();
    let (forward, backward) = {
        let s = session(&model, &o);
        (run(&s, &fr.a, &fr.b), run(&s, &fr.b, &fr.a))
    };
    assert_ne!(bits(&forward), bits(&backward));
    let (a, b) = (fr.a, fr.b);
    struct Shared<T>(T);
    unsafe impl<T> Send for Shared<T> {}
    unsafe impl<T> Sync for Shared<T> {}
    let (a, b, o) = (Shared(a), Shared(b), Shared(o));
    std::thread::scope(|scope| {
        let workers: Vec<_> = [false, true]
            .into_iter()
            .map(|reverse| {
                let (model, a, b, o) = (&model, &a, &b, &o);
                scope.spawn(move || {
                    let s = session(model, &o.0);
                    (0..2)
                        .map(|_| {
                            if reverse {
                                run(&s, &b.0, &a.0)
                            } else {
                                run(&s, &a.0, &b.0)
                            }
                        })
                        .collect::<Vec<_>>()
                })
            })
            .collect();
        let results: Vec<_> = workers.into_iter().map(|w| w.join().unwrap()).collect();
        for r in &results[0] {
            assert_eq!(
                bits(r),
                bits(&forward),
                "thread 1 differs from the single-thread flow"
            );
        }
        for r in &results[1] {
            assert_eq!(
                bits(r),
                bits(&backward),
                "thread 2 differs from the single-thread flow"
            );
        }
    });
}

#[test]
fn a_panicking_run_poisons_the_session() {
    let model = bundled();
    let fr = frames(CsflowPixelFormat::Rgb8);
    let s = session(&model, &options());
    let mut flow = vec![0f32; (W * H * 2) as usize];
    unsafe {
        csflow::capi::testing::panic_on_next_run(s.0);
        expect(
            csflow_session_run(s.0, &fr.a, &fr.b, flow.as_mut_ptr(), 8 * W as usize),
            CsflowStatus::Internal,
            &["panic in the engine", "test-induced panic", "now poisoned"],
        );
        expect(
            csflow_session_run(s.0, &fr.a, &fr.b, flow.as_mut_ptr(), 8 * W as usize),
            CsflowStatus::SessionPoisoned,
            &["poisoned", "create a new one"],
        );
    }
    // Other sessions are unaffected.
    let other = session(&model, &options());
    run(&other, &fr.a, &fr.b);
}

#[test]
fn a_session_in_use_answers_busy_and_stays_usable() {
    let model = bundled();
    let fr = frames(CsflowPixelFormat::Rgb8);
    let s = session(&model, &options());
    let reference = run(&s, &fr.a, &fr.b);
    let mut flow = vec![0f32; (W * H * 2) as usize];
    unsafe {
        let held = csflow::capi::testing::hold_busy(s.0).expect("an idle session");
        expect(
            csflow_session_run(s.0, &fr.a, &fr.b, flow.as_mut_ptr(), 8 * W as usize),
            CsflowStatus::Busy,
            &["csflow_session_run", "another thread is using this session"],
        );
        // Information and cancel do not need the session's state.
        let mut info = std::mem::zeroed::<CsflowSessionInfo>();
        info.struct_size = std::mem::size_of::<CsflowSessionInfo>();
        expect(
            csflow_session_get_info(s.0, &mut info),
            CsflowStatus::Ok,
            &[],
        );
        assert_eq!(info.max_width, W);
        expect(csflow_session_cancel(s.0), CsflowStatus::Ok, &[]);
        drop(held);
        expect(
            csflow_session_cancel(ptr::null()),
            CsflowStatus::NullArgument,
            &["session"],
        );
    }
    assert_eq!(bits(&run(&s, &fr.a, &fr.b)), bits(&reference));
}

/// Four threads on one session (forbidden by the header, and now detected): every call either runs
/// alone and gives the right flow, or returns BUSY having done nothing.
#[test]
fn four_threads_on_one_session_get_busy_never_wrong_flow() {
    struct Shared(*mut CsflowSession, CsflowImage, CsflowImage);
    // SAFETY: the point of the test: the session pointer is shared, and the library detects it; the
    // frames are read only.
    unsafe impl Sync for Shared {}
    let model = bundled();
    let fr = frames(CsflowPixelFormat::Rgb8);
    let s = session(&model, &options());
    let reference = bits(&run(&s, &fr.a, &fr.b));
    let shared = Shared(s.0, fr.a, fr.b);
    let counts: Vec<(usize, usize)> = std::thread::scope(|scope| {
        let workers: Vec<_> = (0..4)
            .map(|_| {
                let (shared, reference) = (&shared, &reference);
                scope.spawn(move || {
                    let (mut ok, mut busy) = (0, 0);
                    for _ in 0..6 {
                        let mut flow = vec![f32::NAN; (W * H * 2) as usize];
                        let Shared(session, a, b) = shared;
                        let st = unsafe {
                            csflow_session_run(*session, a, b, flow.as_mut_ptr(), 8 * W as usize)
                        };
                        match st {
                            CsflowStatus::Ok => {
                                assert_eq!(
                                    &bits(&flow),
                                    reference,
                                    "a concurrent run gave wrong flow"
                                );
                                ok += 1;
                            }
                            CsflowStatus::Busy => busy += 1,
                            other => panic!("status {other:?}: {}", last_error()),
                        }
                    }
                    (ok, busy)
                })
            })
            .collect();
        workers.into_iter().map(|w| w.join().unwrap()).collect()
    });
    let ok: usize = counts.iter().map(|c| c.0).sum();
    let busy: usize = counts.iter().map(|c| c.1).sum();
    println!("4 threads x 6 calls on one session: {ok} ran, {busy} busy");
    assert!(ok > 0);
}

#[test]
fn cancel_from_another_thread_stops_a_run() {
    struct Shared(*mut CsflowSession);
    // SAFETY: csflow_session_cancel may be called from any thread during a run.
    unsafe impl Sync for Shared {}
    let model = bundled();
    let fr = frames(CsflowPixelFormat::Rgb8);
    let mut o = options();
    o.iterations = 100;
    let s = session(&model, &o);
    let shared = &Shared(s.0);
    let done = std::sync::atomic::AtomicBool::new(false);
    let mut flow = vec![0f32; (W * H * 2) as usize];
    let status = std::thread::scope(|scope| {
        scope.spawn(|| {
            while !done.load(std::sync::atomic::Ordering::Relaxed) {
                std::thread::sleep(std::time::Duration::from_millis(20));
                let Shared(session) = shared;
                assert_eq!(unsafe { csflow_session_cancel(*session) }, CsflowStatus::Ok);
            }
        });
        let st =
            unsafe { csflow_session_run(s.0, &fr.a, &fr.b, flow.as_mut_ptr(), 8 * W as usize) };
        done.store(true, std::sync::atomic::Ordering::Relaxed);
        st
    });
    expect(status, CsflowStatus::Cancelled, &["cancelled"]);
    run(&s, &fr.a, &fr.b);
}

#[test]
fn limits_on_options_are_invalid_arguments() {
    let model = bundled();
    let mut size = 0usize;
    for (edit, needle) in [
        (
            (|o: &mut CsflowSessionOptions| o.iterations = 100_000)
                as fn(&mut CsflowSessionOptions),
            "iters 100000",
        ),
        (|o| o.iterations = u32::MAX, "iters"),
        (|o| o.threads = 1000, "threads 1000"),
        (
            |o| {
                o.max_width = 1 << 30;
                o.max_height = 1 << 30
            },
            "max size",
        ),
        (
            |o| {
                o.max_width = 1 << 31;
                o.max_height = 1 << 30
            },
            "max size",
        ),
        (|o| o.max_width = u32::MAX, "max size"),
    ] {
        let mut o = options();
        edit(&mut o);
        expect(
            unsafe { csflow_session_arena_size(model.0, &o, &mut size) },
            CsflowStatus::InvalidArgument,
            &[needle],
        );
        let mut s = ptr::null_mut();
        expect(
            unsafe { csflow_session_create(model.0, &o, &mut s) },
            CsflowStatus::InvalidArgument,
            &[needle],
        );
        assert!(s.is_null());
    }
}

/// Version-2 session options from C: worker affinity and scheduling, and their refusals.
#[test]
fn worker_affinity_and_scheduling_options() {
    use CsflowStatus::*;
    let model = bundled();
    let mut s = ptr::null_mut();
    unsafe {
        // A version-1 struct (no YUV, affinity or scheduling fields) still works.
        let mut o = options();
        o.struct_size = CSFLOW_SESSION_OPTIONS_SIZE_V1;
        o.cpu_core_count = 99; // beyond struct_size: not read
        expect(csflow_session_create(model.0, &o, &mut s), Ok, &[]);
        csflow_session_free(s);
        let allowed = csflow::CpuSet::of_current_thread().unwrap();
        let cores: Vec<u32> = allowed.cores().map(|c| c as u32).collect();
        let mut o = options();
        o.cpu_cores = cores.as_ptr();
        o.cpu_core_count = cores.len();
        o.sched_policy = CsflowSchedPolicy::Other as i32;
        o.sched_priority = 10;
        expect(csflow_session_create(model.0, &o, &mut s), Ok, &[]);
        csflow_session_free(s);
        let outside = [1023u32];
        o.cpu_cores = outside.as_ptr();
        o.cpu_core_count = 1;
        expect(
            csflow_session_create(model.0, &o, &mut s),
            Unsupported,
            &["cannot pin worker", "{1023}"],
        );
        assert!(s.is_null());
        o.cpu_core_count = 0;
        expect(
            csflow_session_create(model.0, &o, &mut s),
            InvalidArgument,
            &["cpu_cores", "give both or neither"],
        );
        let bad = [1024u32];
        o.cpu_cores = bad.as_ptr();
        o.cpu_core_count = 1;
        expect(
            csflow_session_create(model.0, &o, &mut s),
            InvalidArgument,
            &["CPU 1024 is out of range"],
        );
        let mut o = options();
        o.sched_policy = CsflowSchedPolicy::Fifo as i32;
        o.sched_priority = 0;
        expect(
            csflow_session_create(model.0, &o, &mut s),
            InvalidArgument,
            &["SCHED_FIFO priority 0 is out of range 1..=99"],
        );
    }
}

/// Packs `w`x`h` RGB into YUV `format` in one buffer with row stride `stride` (BT.601 limited,
/// rounded; chroma of each block's top-left pixel). Any encoder will do: the tests compare paths.
fn to_yuv(rgb: &[u8], w: usize, h: usize, format: CsflowPixelFormat, stride: usize) -> Vec<u8> {
    let yuv = |x: usize, y: usize| {
        let p = &rgb[3 * (y * w + x)..];
        let (r, g, b) = (p[0] as f32, p[1] as f32, p[2] as f32);
        [
            (16.0 + 0.257 * r + 0.504 * g + 0.098 * b).round() as u8,
            (128.0 - 0.148 * r - 0.291 * g + 0.439 * b).round() as u8,
            (128.0 + 0.439 * r - 0.368 * g - 0.071 * b).round() as u8,
        ]
    };
    let rows = if matches!(format, CsflowPixelFormat::Yuyv | CsflowPixelFormat::Uyvy) {
        h
    } else {
        h * 3 / 2
    };
    let mut out = vec![0u8; rows * stride];
    match format {
        CsflowPixelFormat::Yuyv | CsflowPixelFormat::Uyvy => {
            for y in 0..h {
                for x in (0..w).step_by(2) {
                    let (a, b) = (yuv(x, y), yuv(x + 1, y));
                    let q = if format == CsflowPixelFormat::Yuyv {
                        [a[0], a[1], b[0], a[2]]
                    } else {
                        [a[1], a[0], a[2], b[0]]
                    };
                    out[y * stride + 2 * x..][..4].copy_from_slice(&q);
                }
            }
        }
        _ => {
            for y in 0..h {
                for x in 0..w {
                    out[y * stride + x] = yuv(x, y)[0];
                }
            }
            for by in 0..h / 2 {
                for bx in 0..w / 2 {
                    let c = yuv(2 * bx, 2 * by);
                    let base = h * stride;
                    match format {
                        CsflowPixelFormat::Nv12 => {
                            out[base + by * stride + 2 * bx..][..2].copy_from_slice(&[c[1], c[2]])
                        }
                        CsflowPixelFormat::Nv21 => {
                            out[base + by * stride + 2 * bx..][..2].copy_from_slice(&[c[2], c[1]])
                        }
                        _ => {
                            out[base + by * (stride / 2) + bx] = c[1];
                            out[base + (h / 2 + by) * (stride / 2) + bx] = c[2];
                        }
                    }
                }
            }
        }
    }
    out
}

/// YUV frames through `csflow_session_run` (planes in one buffer) and `csflow_session_run_planar`
/// (planes as separate pointers) give the flow of the safe Rust API, bit for bit, with the session's
/// YUV encoding; bad planar descriptors are reported.
#[test]
fn yuv_frames_in_one_buffer_and_in_planes_match_the_rust_api() {
    use CsflowStatus::*;
    let model = bundled();
    let rmodel = csflow::Model::bundled().unwrap();
    let fr = frames(CsflowPixelFormat::Rgb8);
    let packed: Vec<Vec<u8>> = [fr.a, fr.b]
        .iter()
        .map(|img| {
            (0..H as usize)
                .flat_map(|y| unsafe {
                    std::slice::from_raw_parts(
                        img.data.cast::<u8>().add(y * img.stride),
                        3 * W as usize,
                    )
                })
                .copied()
                .collect()
        })
        .collect();
    let (w, h) = (W as usize, H as usize);
    let stride = 2 * w + 16;
    for (format, matrix, range) in [
        (
            CsflowPixelFormat::Nv12,
            CsflowYuvMatrix::Bt601,
            CsflowYuvRange::Limited,
        ),
        (
            CsflowPixelFormat::Nv21,
            CsflowYuvMatrix::Bt709,
            CsflowYuvRange::Full,
        ),
        (
            CsflowPixelFormat::I420,
            CsflowYuvMatrix::Bt709,
            CsflowYuvRange::Limited,
        ),
        (
            CsflowPixelFormat::Yuyv,
            CsflowYuvMatrix::Bt601,
            CsflowYuvRange::Full,
        ),
        (
            CsflowPixelFormat::Uyvy,
            CsflowYuvMatrix::Bt601,
            CsflowYuvRange::Limited,
        ),
    ] {
        let mut o = options();
        o.yuv_matrix = matrix as i32;
        o.yuv_range = range as i32;
        let sess = session(&model, &o);
        let bufs: Vec<Vec<u8>> = packed
            .iter()
            .map(|p| to_yuv(p, w, h, format, stride))
            .collect();
        let one = |b: &Vec<u8>| CsflowImage {
            data: b.as_ptr().cast(),
            stride,
            width: W,
            height: H,
            pixel_format: format as i32,
        };
        let contiguous = run(&sess, &one(&bufs[0]), &one(&bufs[1]));
        // The same planes through separate pointers.
        let planar = |b: &Vec<u8>| {
            let mut p = CsflowPlanarImage {
                struct_size: std::mem::size_of::<CsflowPlanarImage>(),
                width: W,
                height: H,
                pixel_format: format as i32,
                reserved: 0,
                planes: [ptr::null(); 3],
                strides: [0; 3],
            };
            let base = b.as_ptr();
            let offsets = match format {
                CsflowPixelFormat::Nv12 | CsflowPixelFormat::Nv21 => {
                    vec![(0, stride), (h * stride, stride)]
                }
                CsflowPixelFormat::I420 => vec![
                    (0, stride),
                    (h * stride, stride / 2),
                    (h * stride + h / 2 * stride / 2, stride / 2),
                ],
                _ => vec![(0, stride)],
            };
            for (i, (off, st)) in offsets.into_iter().enumerate() {
                p.planes[i] = unsafe { base.add(off) }.cast();
                p.strides[i] = st;
            }
            p
        };
        let (pa, pb) = (planar(&bufs[0]), planar(&bufs[1]));
        let mut flow = vec![f32::NAN; w * h * 2];
        let out = CsflowFlowOutput {
            struct_size: std::mem::size_of::<CsflowFlowOutput>(),
            flow: flow.as_mut_ptr(),
            flow_stride: 8 * w,
            low: ptr::null_mut(),
            initial: ptr::null_mut(),
        };
        let st = unsafe { csflow_session_run_planar(sess.0, &pa, &pb, &out) };
        assert_eq!(st, Ok, "{}", last_error());
        assert_eq!(bits(&flow), bits(&contiguous), "{format:?}");
        // The safe API.
        let rformat = match format {
            CsflowPixelFormat::Nv12 => csflow::PixelFormat::Nv12,
            CsflowPixelFormat::Nv21 => csflow::PixelFormat::Nv21,
            CsflowPixelFormat::I420 => csflow::PixelFormat::I420,
            CsflowPixelFormat::Yuyv => csflow::PixelFormat::Yuyv,
            _ => csflow::PixelFormat::Uyvy,
        };
        let yuv = csflow::YuvEncoding {
            matrix: if matrix == CsflowYuvMatrix::Bt601 {
                csflow::YuvMatrix::Bt601
            } else {
                csflow::YuvMatrix::Bt709
            },
            range: if range == CsflowYuvRange::Limited {
                csflow::YuvRange::Limited
            } else {
                csflow::YuvRange::Full
            },
        };
        let mut rs = csflow::Session::new(
            &rmodel,
            csflow::SessionOptions {
                max_width: w,
                max_height: h,
                threads: 2,
                yuv,
                ..Default::default()
            },
        )
        .unwrap();
        let ia = csflow::Image::new(&bufs[0], w, h, stride, rformat).unwrap();
        let ib = csflow::Image::new(&bufs[1], w, h, stride, rformat).unwrap();
        let mut rflow = vec![0f32; w * h * 2];
        rs.run(&ia, &ib, &mut csflow::FlowOutput::dense(&mut rflow, w))
            .unwrap();
        assert_eq!(bits(&rflow), bits(&contiguous), "{format:?}");

        unsafe {
            let mut odd = pa;
            odd.width = W - 1;
            let mut odd_b = pb;
            odd_b.width = W - 1;
            expect(
                csflow_session_run_planar(sess.0, &odd, &odd_b, &out),
                InvalidArgument,
                &["frame1", "even width"],
            );
            let mut c = one(&bufs[0]);
            c.width = W - 1;
            expect(
                csflow_session_run(sess.0, &c, &c, flow.as_mut_ptr(), 8 * w),
                InvalidArgument,
                &["frame1", "even width"],
            );
            let short = CsflowImage {
                stride: if format_planes(format) == 1 {
                    2 * w - 2
                } else {
                    w - 2
                },
                ..one(&bufs[0])
            };
            expect(
                csflow_session_run(sess.0, &short, &short, flow.as_mut_ptr(), 8 * w),
                InvalidArgument,
                &["frame1->stride"],
            );
            let mut extra = pa;
            extra.planes[format_planes(format)..].fill(bufs[0].as_ptr().cast());
            if format_planes(format) < 3 {
                expect(
                    csflow_session_run_planar(sess.0, &extra, &pb, &out),
                    InvalidArgument,
                    &["frame1->planes[", "unused ones must be NULL"],
                );
            }
            let mut missing = pb;
            missing.planes[format_planes(format) - 1] = ptr::null();
            expect(
                csflow_session_run_planar(sess.0, &pa, &missing, &out),
                NullArgument,
                &["frame2->planes["],
            );
            let mut small = pa;
            small.struct_size = 8;
            expect(
                csflow_session_run_planar(sess.0, &small, &pb, &out),
                InvalidArgument,
                &["frame1->struct_size is 8"],
            );
            let mut reserved = pa;
            reserved.reserved = 1;
            expect(
                csflow_session_run_planar(sess.0, &reserved, &pb, &out),
                InvalidArgument,
                &["frame1->reserved"],
            );
        }
    }
}

fn format_planes(format: CsflowPixelFormat) -> usize {
    match format {
        CsflowPixelFormat::Nv12 | CsflowPixelFormat::Nv21 => 2,
        CsflowPixelFormat::I420 => 3,
        _ => 1,
    }
}

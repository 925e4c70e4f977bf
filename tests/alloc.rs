//! Running a frame allocates nothing: all memory is planned when the session is created.

mod common;
use common::*;
use csflow::{
    Budget, EncoderBands, FlowOutput, PlaneMut, Precision, Session, SessionOptions, Stream,
    StreamOptions, StreamOutput, WarmStart,
};
use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicUsize, Ordering};

struct Counting;

static ALLOCATIONS: AtomicUsize = AtomicUsize::new(0);

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        ALLOCATIONS.fetch_add(1, Ordering::SeqCst);
        System.alloc(layout)
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        System.dealloc(ptr, layout)
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        ALLOCATIONS.fetch_add(1, Ordering::SeqCst);
        System.realloc(ptr, layout, new_size)
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

/// The counter is global: the tests take turns.
static ONE_AT_A_TIME: std::sync::Mutex<()> = std::sync::Mutex::new(());

/// Counted from the very first frame: worker start-up and the first blocking waits happen when the
/// session is created. Thirty frames, because a job queue that allocates a block every few dozen
/// entries would show up only then. Every precision profile, with and without stage timing.
#[test]
fn running_frames_allocates_nothing() {
    let _turn = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    for precision in [Precision::F32, Precision::F16, Precision::Int8] {
        frames_allocate_nothing(precision);
    }
}

fn frames_allocate_nothing(precision: Precision) {
    let fx = Fixture::load("bundled-kitti-1");
    let options = SessionOptions {
        precision,
        ..fx.options()
    };
    let mut session = Session::new(&fx.model(), options).unwrap();
    let f1 =
        csflow::Image::packed(&fx.image1, fx.width, fx.height, csflow::PixelFormat::Rgb8).unwrap();
    let f2 =
        csflow::Image::packed(&fx.image2, fx.width, fx.height, csflow::PixelFormat::Rgb8).unwrap();
    // Camera-native input converts inside the engine, also without allocating: NV12 (planes in one
    // buffer, contents arbitrary) on every other frame, on a fixture of even size.
    let (w, h) = (fx.width & !1, fx.height & !1);
    let nv12 = vec![77u8; w * h * 3 / 2];
    let y1 = csflow::Image::new(&nv12, w, h, w, csflow::PixelFormat::Nv12).unwrap();
    let (mut flow, mut low) = (vec![0f32; fx.flow_up.len()], vec![0f32; fx.low_len()]);
    let mut frame = 0;
    let mut run = |session: &mut Session| {
        let mut out = csflow::FlowOutput {
            flow: &mut flow,
            stride: 2 * fx.width,
            low: Some(&mut low),
            initial: None,
        };
        let (a, b) = if frame % 2 == 0 {
            (&f1, &f2)
        } else {
            (&y1, &y1)
        };
        // Per-stage timing (clock reads, atomic counters) on every third frame.
        session.set_stage_timing(frame % 3 == 2);
        frame += 1;
        session.run(a, b, &mut out).unwrap();
    };
    let before = ALLOCATIONS.load(Ordering::SeqCst);
    for _ in 0..30 {
        run(&mut session);
    }
    let during = ALLOCATIONS.load(Ordering::SeqCst) - before;
    assert_eq!(
        during, 0,
        "{precision:?}: {during} allocations during thirty frames"
    );
    // The counter works: the same test would see the allocations of a session being created.
    let probe = ALLOCATIONS.load(Ordering::SeqCst);
    drop(Session::new(&fx.model(), fx.options()).unwrap());
    assert!(ALLOCATIONS.load(Ordering::SeqCst) > probe);
}

/// A stream's pushes allocate nothing either: warm start, both directions, the validity map and a
/// budget with a deadline and a threshold (clock readings) included.
#[test]
fn pushing_frames_allocates_nothing() {
    let _turn = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    for precision in [Precision::F32, Precision::Int8] {
        pushes_allocate_nothing(precision);
    }
}

fn pushes_allocate_nothing(precision: Precision) {
    let fx = Fixture::load("bundled-kitti-1");
    let options = SessionOptions {
        precision,
        ..fx.options()
    };
    let stream_options = StreamOptions {
        warm_start: WarmStart::AddToInitial,
        bidirectional: true,
        ..Default::default()
    };
    let mut stream = Stream::new(&fx.model(), options, stream_options).unwrap();
    stream
        .session_mut()
        .set_budget(Budget {
            deadline: Some(std::time::Duration::from_secs(60)),
            converge_below: Some(1e-6),
            ..Default::default()
        })
        .unwrap();
    let frames = [&fx.image1, &fx.image2];
    let (w, h) = (fx.width, fx.height);
    let (mut flow, mut back, mut valid) = (
        vec![0f32; 2 * w * h],
        vec![0f32; 2 * w * h],
        vec![0u8; w * h],
    );
    let before = ALLOCATIONS.load(Ordering::SeqCst);
    for k in 0..30 {
        let frame = csflow::Image::packed(frames[k % 2], w, h, csflow::PixelFormat::Rgb8).unwrap();
        let mut out = StreamOutput {
            flow: FlowOutput::dense(&mut flow, w),
            backward: Some(PlaneMut {
                data: &mut back,
                stride: 2 * w,
            }),
            validity: Some(PlaneMut {
                data: &mut valid,
                stride: w,
            }),
        };
        let report = stream.push(&frame, &mut out).unwrap();
        assert_eq!(report.is_some(), k > 0);
    }
    let during = ALLOCATIONS.load(Ordering::SeqCst) - before;
    assert_eq!(
        during, 0,
        "{precision:?}: {during} allocations during thirty pushes"
    );
}

/// Frames large enough for the encoders to run in bands (`EncoderBands::Auto`) allocate nothing
/// either: an f32 session at 1024×1032 (half-resolution buffers just over 64 MiB), one iteration.
#[test]
fn banded_encoders_allocate_nothing() {
    let _turn = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let model = csflow::Model::bundled_for(&[Precision::F32]).unwrap();
    let (w, h) = (1024, 1032);
    let options = SessionOptions {
        max_width: w,
        max_height: h,
        iters: 1,
        ..Default::default()
    };
    let whole = SessionOptions {
        encoder_bands: EncoderBands::Never,
        ..options
    };
    let bytes = |o: &SessionOptions| o.arena_bytes_for(&model).unwrap();
    assert!(bytes(&options) < bytes(&whole), "bands at this size");
    let mut session = Session::new(&model, options).unwrap();
    let rgb: Vec<u8> = (0..w * h * 3).map(|i| (i * 31 % 251) as u8).collect();
    let frame = csflow::Image::packed(&rgb, w, h, csflow::PixelFormat::Rgb8).unwrap();
    let mut flow = vec![0f32; 2 * w * h];
    let before = ALLOCATIONS.load(Ordering::SeqCst);
    for _ in 0..2 {
        let mut out = FlowOutput::dense(&mut flow, w);
        session.run(&frame, &frame, &mut out).unwrap();
    }
    let during = ALLOCATIONS.load(Ordering::SeqCst) - before;
    assert_eq!(during, 0, "{during} allocations during two banded frames");
}

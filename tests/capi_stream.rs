//! The C ABI of streams and budgets called from Rust: misuse gives the documented status and a
//! message naming the problem; streamed and backward flows equal `csflow_session_run` bit for bit;
//! budgets and their reports.

use csflow::capi::*;
use std::ffi::{c_char, CStr};
use std::ptr;

const W: u32 = 160;
const H: u32 = 128;

fn last_error() -> String {
    let mut buf = [0 as c_char; 2048];
    let mut needed = 0usize;
    unsafe { csflow_last_error(buf.as_mut_ptr(), buf.len(), &mut needed) };
    unsafe { CStr::from_ptr(buf.as_ptr()) }
        .to_string_lossy()
        .into_owned()
}

#[track_caller]
fn expect(status: CsflowStatus, want: CsflowStatus, needles: &[&str]) {
    let msg = last_error();
    assert_eq!(status, want, "message: {msg}");
    for n in needles {
        assert!(msg.contains(n), "message {msg:?} does not mention {n:?}");
    }
}

fn frames() -> Vec<Vec<u8>> {
    ["small_1", "small_2", "medium_1"]
        .iter()
        .map(|name| {
            let path = format!(
                "{}/tests/fixtures/pairs/{name}.png",
                env!("CARGO_MANIFEST_DIR")
            );
            image::open(path).unwrap().to_rgb8().into_raw()
        })
        .collect()
}

fn view(data: &[u8], w: u32, h: u32) -> CsflowImage {
    CsflowImage {
        data: data.as_ptr().cast(),
        stride: 3 * W as usize,
        width: w,
        height: h,
        pixel_format: CsflowPixelFormat::Rgb8 as i32,
    }
}

struct Handles {
    model: *mut CsflowModel,
    session: *mut CsflowSession,
    stream: *mut CsflowStream,
}

impl Drop for Handles {
    fn drop(&mut self) {
        unsafe {
            csflow_stream_free(self.stream);
            csflow_session_free(self.session);
            csflow_model_free(self.model);
        }
    }
}

fn session_options(iterations: u32) -> CsflowSessionOptions {
    let mut o: CsflowSessionOptions = unsafe { std::mem::zeroed() };
    unsafe { csflow_session_options_default(&mut o) };
    o.max_width = W;
    o.max_height = H;
    o.iterations = iterations;
    o.threads = 2;
    o.precision = CsflowPrecision::Int8 as i32;
    o
}

fn stream_options(bidirectional: bool) -> CsflowStreamOptions {
    let mut o: CsflowStreamOptions = unsafe { std::mem::zeroed() };
    unsafe { csflow_stream_options_default(&mut o) };
    o.bidirectional = u32::from(bidirectional);
    o
}

fn handles(iterations: u32, bidirectional: bool) -> Handles {
    let mut h = Handles {
        model: ptr::null_mut(),
        session: ptr::null_mut(),
        stream: ptr::null_mut(),
    };
    let so = session_options(iterations);
    let sto = stream_options(bidirectional);
    unsafe {
        assert_eq!(csflow_model_load_bundled(&mut h.model), CsflowStatus::Ok);
        assert_eq!(
            csflow_session_create(h.model, &so, &mut h.session),
            CsflowStatus::Ok
        );
        assert_eq!(
            csflow_stream_create(h.model, &so, &sto, &mut h.stream),
            CsflowStatus::Ok
        );
    }
    h
}

fn output(flow: &mut [f32]) -> CsflowStreamOutput {
    let mut o: CsflowStreamOutput = unsafe { std::mem::zeroed() };
    o.struct_size = std::mem::size_of::<CsflowStreamOutput>();
    o.flow = flow.as_mut_ptr();
    o.flow_stride = 8 * W as usize;
    o
}

fn report() -> CsflowStreamReport {
    let mut r: CsflowStreamReport = unsafe { std::mem::zeroed() };
    r.struct_size = std::mem::size_of::<CsflowStreamReport>();
    r
}

fn budget() -> CsflowBudget {
    let mut b: CsflowBudget = unsafe { std::mem::zeroed() };
    unsafe { csflow_budget_default(&mut b) };
    b
}

fn bits(v: &[f32]) -> Vec<u32> {
    v.iter().map(|x| x.to_bits()).collect()
}

#[test]
fn stream_misuse_is_reported() {
    let frames = frames();
    let h = handles(1, false);
    let a = view(&frames[0], W, H);
    let mut flow = vec![0f32; 2 * (W * H) as usize];
    let out = output(&mut flow);
    let mut r = report();
    unsafe {
        expect(
            csflow_stream_push(ptr::null_mut(), &a, &out, &mut r),
            CsflowStatus::NullArgument,
            &["`stream`"],
        );
        expect(
            csflow_stream_reset(ptr::null_mut()),
            CsflowStatus::NullArgument,
            &["`stream`"],
        );
        let so = session_options(1);
        let mut stream = ptr::null_mut();
        expect(
            csflow_stream_create(ptr::null(), &so, ptr::null(), &mut stream),
            CsflowStatus::NullArgument,
            &["`model`"],
        );
        expect(
            csflow_stream_create(h.model, &so, ptr::null(), ptr::null_mut()),
            CsflowStatus::NullArgument,
            &["`stream`"],
        );
        let mut small = stream_options(false);
        small.struct_size = 8;
        expect(
            csflow_stream_create(h.model, &so, &small, &mut stream),
            CsflowStatus::InvalidArgument,
            &["stream_options->struct_size is 8"],
        );
        let mut bad = stream_options(false);
        bad.warm_start = 9;
        expect(
            csflow_stream_create(h.model, &so, &bad, &mut stream),
            CsflowStatus::InvalidArgument,
            &["warm_start value 9"],
        );
        let mut bad = stream_options(false);
        bad.bidirectional = 2;
        expect(
            csflow_stream_create(h.model, &so, &bad, &mut stream),
            CsflowStatus::InvalidArgument,
            &["bidirectional is 2"],
        );
        let mut bad = stream_options(true);
        bad.consistency_beta = f32::NAN;
        expect(
            csflow_stream_create(h.model, &so, &bad, &mut stream),
            CsflowStatus::InvalidArgument,
            &["beta NaN"],
        );
        assert!(stream.is_null());

        expect(
            csflow_stream_push(h.stream, ptr::null(), &out, &mut r),
            CsflowStatus::NullArgument,
            &["`frame`"],
        );
        // The first frame needs no output.
        r.has_flow = 7;
        expect(
            csflow_stream_push(h.stream, &a, ptr::null(), &mut r),
            CsflowStatus::Ok,
            &[],
        );
        assert_eq!(r.has_flow, 0);
        let b = view(&frames[1], W, H);
        expect(
            csflow_stream_push(h.stream, &b, ptr::null(), &mut r),
            CsflowStatus::NullArgument,
            &["`output`"],
        );
        let mut no_flow = out;
        no_flow.flow = ptr::null_mut();
        expect(
            csflow_stream_push(h.stream, &b, &no_flow, &mut r),
            CsflowStatus::NullArgument,
            &["`flow`"],
        );
        let mut unsized_out = out;
        unsized_out.struct_size = 0;
        expect(
            csflow_stream_push(h.stream, &b, &unsized_out, &mut r),
            CsflowStatus::InvalidArgument,
            &["output->struct_size is 0"],
        );
        let mut small_report = report();
        small_report.struct_size = 4;
        expect(
            csflow_stream_push(h.stream, &b, &out, &mut small_report),
            CsflowStatus::InvalidArgument,
            &["report->struct_size is 4"],
        );
        let mut validity = vec![0u8; (W * H) as usize];
        let mut with_validity = out;
        with_validity.validity = validity.as_mut_ptr();
        with_validity.validity_stride = W as usize;
        expect(
            csflow_stream_push(h.stream, &b, &with_validity, &mut r),
            CsflowStatus::InvalidArgument,
            &["bidirectional"],
        );
        let shorter = view(&frames[1], W - 8, H);
        expect(
            csflow_stream_push(h.stream, &shorter, &out, &mut r),
            CsflowStatus::InvalidArgument,
            &["152x128", "160x128", "reset"],
        );
        // Still usable: the kept frame is frame 0.
        expect(
            csflow_stream_push(h.stream, &b, &out, &mut r),
            CsflowStatus::Ok,
            &[],
        );
        assert_eq!((r.has_flow, r.has_backward, r.iterations), (1, 0, 1));
        expect(csflow_stream_reset(h.stream), CsflowStatus::Ok, &[]);
        expect(
            csflow_stream_push(h.stream, &shorter, ptr::null(), ptr::null_mut()),
            CsflowStatus::Ok,
            &[],
        );

        let mut b1 = budget();
        b1.struct_size = 3;
        expect(
            csflow_stream_set_budget(h.stream, &b1),
            CsflowStatus::InvalidArgument,
            &["budget->struct_size is 3"],
        );
        let mut b2 = budget();
        b2.deadline_us = -5;
        expect(
            csflow_session_set_budget(h.session, &b2),
            CsflowStatus::InvalidArgument,
            &["deadline_us is -5"],
        );
        let mut b3 = budget();
        b3.converge_below = f32::NAN;
        expect(
            csflow_session_set_budget(h.session, &b3),
            CsflowStatus::InvalidArgument,
            &["converge_below"],
        );
        expect(
            csflow_session_set_budget(ptr::null_mut(), ptr::null()),
            CsflowStatus::NullArgument,
            &["`session`"],
        );
        let mut bad_report: CsflowRunReport = std::mem::zeroed();
        let plain = CsflowFlowOutput {
            struct_size: std::mem::size_of::<CsflowFlowOutput>(),
            flow: flow.as_mut_ptr(),
            flow_stride: 8 * W as usize,
            low: ptr::null_mut(),
            initial: ptr::null_mut(),
        };
        expect(
            csflow_session_run_budgeted(h.session, &a, &b, &plain, ptr::null(), &mut bad_report),
            CsflowStatus::InvalidArgument,
            &["report->struct_size is 0"],
        );
        expect(
            csflow_session_run_budgeted(
                h.session,
                &a,
                &b,
                ptr::null(),
                ptr::null(),
                ptr::null_mut(),
            ),
            CsflowStatus::NullArgument,
            &["`output`"],
        );
        csflow_stream_free(ptr::null_mut());
    }
}

#[test]
fn streamed_and_backward_flows_equal_session_runs() {
    let frames = frames();
    let h = handles(2, true);
    let n = 2 * (W * H) as usize;
    let run = |a: &[u8], b: &[u8]| {
        let mut flow = vec![0f32; n];
        let st = unsafe {
            csflow_session_run(
                h.session,
                &view(a, W, H),
                &view(b, W, H),
                flow.as_mut_ptr(),
                8 * W as usize,
            )
        };
        assert_eq!(st, CsflowStatus::Ok, "{}", last_error());
        flow
    };
    for (k, frame) in frames.iter().enumerate() {
        let (mut flow, mut back) = (vec![0f32; n], vec![0f32; n]);
        let mut valid = vec![0u8; (W * H) as usize];
        let mut out = output(&mut flow);
        out.backward = back.as_mut_ptr();
        out.backward_stride = 8 * W as usize;
        out.validity = valid.as_mut_ptr();
        out.validity_stride = W as usize;
        let mut r = report();
        let st = unsafe { csflow_stream_push(h.stream, &view(frame, W, H), &out, &mut r) };
        assert_eq!(st, CsflowStatus::Ok, "{}", last_error());
        if k == 0 {
            assert_eq!(r.has_flow, 0);
            continue;
        }
        assert_eq!((r.has_flow, r.has_backward), (1, 1));
        assert_eq!((r.iterations, r.backward_iterations), (2, 2));
        assert_eq!(r.stop_reason, CsflowStopReason::Completed as i32);
        assert_eq!(bits(&flow), bits(&run(&frames[k - 1], frame)), "pair {k}");
        assert_eq!(bits(&back), bits(&run(frame, &frames[k - 1])), "pair {k}");
        assert!(valid.iter().all(|&v| v == 0 || v == CSFLOW_VALID));
    }
}

#[test]
fn budgets_through_the_c_api() {
    let frames = frames();
    let h = handles(4, false);
    let (a, b) = (view(&frames[0], W, H), view(&frames[1], W, H));
    let mut flow = vec![0f32; 2 * (W * H) as usize];
    let out = CsflowFlowOutput {
        struct_size: std::mem::size_of::<CsflowFlowOutput>(),
        flow: flow.as_mut_ptr(),
        flow_stride: 8 * W as usize,
        low: ptr::null_mut(),
        initial: ptr::null_mut(),
    };
    let mut r: CsflowRunReport = unsafe { std::mem::zeroed() };
    r.struct_size = std::mem::size_of::<CsflowRunReport>();
    let mut zero = budget();
    zero.deadline_us = 0;
    unsafe {
        let st = csflow_session_run_budgeted(h.session, &a, &b, &out, &zero, &mut r);
        assert_eq!(st, CsflowStatus::Ok, "{}", last_error());
        assert_eq!(
            (r.iterations, r.stop_reason),
            (1, CsflowStopReason::Deadline as i32)
        );
        // The per-call budget did not stay: the session's (none) applies again.
        let st = csflow_session_run_budgeted(h.session, &a, &b, &out, ptr::null(), &mut r);
        assert_eq!(st, CsflowStatus::Ok);
        assert_eq!(
            (r.iterations, r.stop_reason),
            (4, CsflowStopReason::Completed as i32)
        );
        let mut two = budget();
        two.max_iterations = 2;
        assert_eq!(csflow_session_set_budget(h.session, &two), CsflowStatus::Ok);
        let st = csflow_session_run_budgeted(h.session, &a, &b, &out, ptr::null(), &mut r);
        assert_eq!(st, CsflowStatus::Ok);
        assert_eq!(
            (r.iterations, r.stop_reason),
            (2, CsflowStopReason::MaxIterations as i32)
        );
        assert!(r.iteration_time_ns > 0);

        let mut settled = budget();
        settled.converge_below = 1e9;
        assert_eq!(
            csflow_stream_set_budget(h.stream, &settled),
            CsflowStatus::Ok
        );
        let mut sr = report();
        let so = output(&mut flow);
        assert_eq!(
            csflow_stream_push(h.stream, &a, &so, &mut sr),
            CsflowStatus::Ok
        );
        assert_eq!(
            csflow_stream_push(h.stream, &b, &so, &mut sr),
            CsflowStatus::Ok
        );
        assert_eq!(
            (sr.iterations, sr.stop_reason),
            (1, CsflowStopReason::Converged as i32)
        );
    }
}

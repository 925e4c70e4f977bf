//! The C ABI of latency budgets and video streams (see `crate::Stream`). Same rules as the rest of
//! the module: every entry point null-checks, catches panics and returns a status.

use super::util::{
    self, entry, fail, read_versioned, write_versioned, Fail, FrameDesc, Guarded, OutPtr,
};
use super::{
    c_enum, caller_arena, read_options, unknown_value, CEnum, CsflowModel, CsflowSession,
    CsflowSessionOptions, CsflowStatus,
};
use crate::{
    Budget, Consistency, FlowOutput, PairReport, PlaneMut, RunReport, Session, StopReason, Stream,
    StreamOptions, StreamOutput, WarmStart,
};
use std::time::Duration;

/// How a stream starts each pair's iterations. Values for `CsflowStreamOptions.warm_start`.
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum CsflowWarmStart {
    /// Every pair starts from the cross-strip initial flow, like `csflow_session_run`.
    Off = 0,
    /// The previous pair's 1/8-resolution flow, projected forward, is added to the initial flow
    /// (the official CSFlow code's scheme).
    AddToInitial = 1,
    /// The projected previous flow replaces the initial flow.
    ReplaceInitial = 2,
}

/// Why a frame's refinement iterations stopped. Values of `CsflowRunReport.stop_reason`.
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum CsflowStopReason {
    /// All of the session's iterations ran.
    Completed = 0,
    /// `CsflowBudget.max_iterations` (below the session's count) was reached.
    MaxIterations = 1,
    /// Another iteration would have overrun `CsflowBudget.deadline_us`.
    Deadline = 2,
    /// The mean update fell below `CsflowBudget.converge_below`.
    Converged = 3,
}

c_enum!(CsflowWarmStart: Off, AddToInitial, ReplaceInitial);

/// `CsflowBudget.deadline_us` value for "no deadline".
pub const CSFLOW_NO_DEADLINE: i64 = -1;
/// Size of the first version of `CsflowBudget`.
pub const CSFLOW_BUDGET_SIZE_V1: usize = 32;
/// Size of the first version of `CsflowRunReport`.
pub const CSFLOW_RUN_REPORT_SIZE_V1: usize = 24;
/// Size of the first version of `CsflowStreamOptions`.
pub const CSFLOW_STREAM_OPTIONS_SIZE_V1: usize = 24;
/// Size of the first version of `CsflowStreamOutput`.
pub const CSFLOW_STREAM_OUTPUT_SIZE_V1: usize = 72;
/// Size of the first version of `CsflowStreamReport`.
pub const CSFLOW_STREAM_REPORT_SIZE_V1: usize = 48;
/// `CsflowStreamOutput.validity` value of a pixel whose forward and backward flows agree; others are 0.
pub const CSFLOW_VALID: u8 = 255;

/// Limits on a frame's refinement iterations. Versioned: fill with `csflow_budget_default` (no
/// limits), then change fields. With no limits, results are deterministic and identical to a run
/// without a budget.
#[repr(C)]
#[derive(Clone, Copy)]
pub struct CsflowBudget {
    /// `sizeof(CsflowBudget)`; set by `csflow_budget_default`.
    pub struct_size: usize,
    /// At most this many iterations; 0 (default) = the session's count. Never more than it.
    pub max_iterations: u32,
    /// Must be 0.
    pub reserved: u32,
    /// Wall-clock microseconds for the iterations, from the start of the first. An iteration starts
    /// only if the slowest so far would still end in time; the first always runs, so 0 gives exactly
    /// one. `CSFLOW_NO_DEADLINE` (-1, default) = none.
    pub deadline_us: i64,
    /// Stop once the mean length of an iteration's update of the 1/8-resolution flow (1/8-scale
    /// pixels) is below this; 0 (default) = never.
    pub converge_below: f32,
    /// Must be 0.
    pub reserved2: u32,
}

/// What a frame's iterations did. Versioned: set `struct_size` before the call.
#[repr(C)]
#[derive(Clone, Copy)]
pub struct CsflowRunReport {
    /// In: `sizeof(CsflowRunReport)` as the caller knows it.
    pub struct_size: usize,
    /// Iterations that ran (at least 1).
    pub iterations: u32,
    /// A `CsflowStopReason` value.
    pub stop_reason: i32,
    /// Wall-clock nanoseconds the iterations took.
    pub iteration_time_ns: u64,
}

/// Options of a stream, fixed at creation. Versioned: fill with `csflow_stream_options_default`.
#[repr(C)]
#[derive(Clone, Copy)]
pub struct CsflowStreamOptions {
    /// `sizeof(CsflowStreamOptions)`; set by `csflow_stream_options_default`.
    pub struct_size: usize,
    /// A `CsflowWarmStart` value. Default `CSFLOW_WARM_START_OFF`.
    pub warm_start: i32,
    /// Non-zero: plan memory for, and compute, each pair's backward flow and the forward-backward
    /// validity map. Default 0.
    pub bidirectional: u32,
    /// Validity test `|f + b(x+f)|^2 < alpha (|f|^2 + |b(x+f)|^2) + beta`: alpha (default 0.01) and
    /// beta in squared pixels (default 0.5); finite, non-negative.
    pub consistency_alpha: f32,
    pub consistency_beta: f32,
}

/// Where `csflow_stream_push` writes a pair's results. Versioned: set `struct_size` and every unused
/// pointer to NULL.
#[repr(C)]
#[derive(Clone, Copy)]
pub struct CsflowStreamOutput {
    /// `sizeof(CsflowStreamOutput)` as the caller knows it.
    pub struct_size: usize,
    /// Required: the forward flow (previous frame to new frame), as `CsflowFlowOutput.flow`.
    pub flow: *mut f32,
    /// Bytes between rows of `flow`: a multiple of 4, at least `8 * width`.
    pub flow_stride: usize,
    /// Optional (NULL): as `CsflowFlowOutput.low` and `.initial`.
    pub low: *mut f32,
    pub initial: *mut f32,
    /// Optional (NULL), bidirectional streams only: the backward flow (new frame to previous), laid
    /// out like `flow` with its own `backward_stride` bytes per row.
    pub backward: *mut f32,
    pub backward_stride: usize,
    /// Optional (NULL), bidirectional streams only: one byte per pixel, `CSFLOW_VALID` where the
    /// forward-backward test passes, 0 where it fails or the forward vector leaves the frame;
    /// `validity_stride` bytes per row (at least `width`).
    pub validity: *mut u8,
    pub validity_stride: usize,
}

/// What a push did. Versioned: set `struct_size` before the call.
#[repr(C)]
#[derive(Clone, Copy)]
pub struct CsflowStreamReport {
    /// In: `sizeof(CsflowStreamReport)` as the caller knows it.
    pub struct_size: usize,
    /// 1 if a flow was written (the stream held a previous frame), 0 for a stream's first frame.
    pub has_flow: u32,
    /// 1 if the backward flow was computed.
    pub has_backward: u32,
    /// The forward pair's iterations, as `CsflowRunReport`.
    pub iterations: u32,
    pub stop_reason: i32,
    pub iteration_time_ns: u64,
    /// The backward pair's (when `has_backward`).
    pub backward_iterations: u32,
    pub backward_stop_reason: i32,
    pub backward_iteration_time_ns: u64,
}

const _: () = {
    assert!(std::mem::size_of::<CsflowBudget>() == CSFLOW_BUDGET_SIZE_V1);
    assert!(std::mem::size_of::<CsflowRunReport>() == CSFLOW_RUN_REPORT_SIZE_V1);
    assert!(std::mem::size_of::<CsflowStreamOptions>() == CSFLOW_STREAM_OPTIONS_SIZE_V1);
    assert!(std::mem::size_of::<CsflowStreamOutput>() == CSFLOW_STREAM_OUTPUT_SIZE_V1);
    assert!(std::mem::size_of::<CsflowStreamReport>() == CSFLOW_STREAM_REPORT_SIZE_V1);
    assert!(CSFLOW_VALID == crate::VALID);
};

/// A session taking frames one at a time (see `csflow_stream_create`). Opaque. Not thread-safe:
/// one thread at a time, like a session.
pub struct CsflowStream {
    state: Guarded<StreamState>,
}

struct StreamState {
    stream: Stream<'static>,
    /// Why the stream refuses work: the message of the panic that poisoned it.
    poisoned: Option<String>,
}

impl CsflowBudget {
    fn defaults() -> CsflowBudget {
        CsflowBudget {
            struct_size: std::mem::size_of::<CsflowBudget>(),
            max_iterations: 0,
            reserved: 0,
            deadline_us: CSFLOW_NO_DEADLINE,
            converge_below: 0.0,
            reserved2: 0,
        }
    }

    fn to_rust(self) -> Result<Budget, Fail> {
        if self.reserved != 0 || self.reserved2 != 0 {
            return Err(fail::invalid("budget.reserved fields must be 0"));
        }
        let deadline = match self.deadline_us {
            CSFLOW_NO_DEADLINE => None,
            us if us >= 0 => Some(Duration::from_micros(us as u64)),
            us => {
                return Err(fail::invalid(format!(
                    "budget.deadline_us is {us}: give microseconds >= 0 or CSFLOW_NO_DEADLINE (-1)"
                )))
            }
        };
        let t = self.converge_below;
        if !(t.is_finite() && t >= 0.0) {
            return Err(fail::invalid(format!(
                "budget.converge_below is {t}: give a finite threshold >= 0 (0 = off)"
            )));
        }
        Ok(Budget {
            max_iters: self.max_iterations as usize,
            deadline,
            converge_below: (t > 0.0).then_some(t),
        })
    }
}

/// A budget from C: NULL is "no limits".
unsafe fn read_budget(budget: *const CsflowBudget) -> Result<Budget, Fail> {
    if budget.is_null() {
        return Ok(Budget::default());
    }
    // SAFETY: the struct pointer is NULL or a versioned struct of at least its `struct_size` (caller contract); the reader checks it before reading further.
    unsafe {
        read_versioned(
            budget,
            "budget",
            CSFLOW_BUDGET_SIZE_V1,
            CsflowBudget::defaults(),
        )
    }?
    .to_rust()
}

fn stop_value(stop: StopReason) -> i32 {
    (match stop {
        StopReason::Completed => CsflowStopReason::Completed,
        StopReason::MaxIterations => CsflowStopReason::MaxIterations,
        StopReason::Deadline => CsflowStopReason::Deadline,
        StopReason::Converged => CsflowStopReason::Converged,
    }) as i32
}

fn nanos(d: Duration) -> u64 {
    u64::try_from(d.as_nanos()).unwrap_or(u64::MAX)
}

/// An optional `CsflowRunReport` out-parameter, checked before the run.
pub(super) struct ReportOut(*mut CsflowRunReport);

impl ReportOut {
    pub unsafe fn new(ptr: *mut CsflowRunReport) -> Result<Option<ReportOut>, Fail> {
        if ptr.is_null() {
            return Ok(None);
        }
        // Checks `struct_size` now, so that a bad one fails before any work.
        let probe = CsflowRunReport {
            struct_size: 0,
            iterations: 0,
            stop_reason: 0,
            iteration_time_ns: 0,
        };
        // SAFETY: the struct pointer is NULL or a versioned struct of at least its `struct_size` (caller contract); the reader checks it before reading further.
        unsafe { write_versioned(ptr, "report", CSFLOW_RUN_REPORT_SIZE_V1, probe) }?;
        Ok(Some(ReportOut(ptr)))
    }

    pub fn write(self, r: RunReport) -> Result<(), Fail> {
        let value = CsflowRunReport {
            struct_size: 0,
            iterations: u32::try_from(r.iterations).unwrap_or(u32::MAX),
            stop_reason: stop_value(r.stop),
            iteration_time_ns: nanos(r.iteration_time),
        };
        // SAFETY: checked by `new`; the caller keeps it writable for the call.
        unsafe { write_versioned(self.0, "report", CSFLOW_RUN_REPORT_SIZE_V1, value) }
    }
}

/// Runs `f` with `budget` in place of the session's own, if given.
pub(super) fn run_with_budget<R>(
    session: &mut Session<'static>,
    budget: Option<Budget>,
    f: impl FnOnce(&mut Session<'static>) -> crate::Result<R>,
) -> crate::Result<R> {
    let Some(budget) = budget else {
        return f(session);
    };
    let kept = session.budget();
    session.set_budget(budget)?;
    let result = f(session);
    session.set_budget(kept)?;
    result
}

/// Fills `budget` with no limits and sets `struct_size`.
///
/// @param budget The caller's struct; every field is overwritten.
/// @return `CSFLOW_STATUS_OK`, `CSFLOW_STATUS_NULL_ARGUMENT`. Thread-safe.
#[no_mangle]
pub unsafe extern "C" fn csflow_budget_default(budget: *mut CsflowBudget) -> CsflowStatus {
    entry("csflow_budget_default", || {
        OutPtr::new(budget, "budget")?.write(CsflowBudget::defaults());
        Ok(())
    })
}

/// Sets the budget of every later run of `session` (`csflow_session_run`, `_run_ex`, `_run_budgeted`
/// without its own).
///
/// @param session The session (not during a run on another thread).
/// @param budget The limits, read during the call; NULL lifts all limits.
/// @return `CSFLOW_STATUS_OK`, `CSFLOW_STATUS_NULL_ARGUMENT`, `CSFLOW_STATUS_INVALID_ARGUMENT` (bad
///         `struct_size`, negative deadline other than -1, negative or NaN threshold, non-zero
///         reserved fields), `CSFLOW_STATUS_UNSUPPORTED` (unknown non-zero fields).
#[no_mangle]
pub unsafe extern "C" fn csflow_session_set_budget(
    session: *mut CsflowSession,
    budget: *const CsflowBudget,
) -> CsflowStatus {
    entry("csflow_session_set_budget", || {
        // SAFETY: a live session (caller contract); its state is reached only through `enter`.
        let mut s = unsafe { util::as_ref(session.cast_const(), "session") }?.enter()?;
        // SAFETY: `budget` is NULL or a versioned struct (caller contract), checked by read_budget.
        let budget = unsafe { read_budget(budget) }?;
        Ok(s.session.set_budget(budget)?)
    })
}

/// `csflow_session_run_ex` with a budget for this call and a report of the iterations.
///
/// @param session,frame1,frame2,output As for `csflow_session_run_ex`.
/// @param budget This call's limits (NULL: the session's, see `csflow_session_set_budget`).
/// @param report Optional (NULL): receives what the iterations did; `struct_size` set by the caller.
/// @return As `csflow_session_run_ex`, and `CSFLOW_STATUS_INVALID_ARGUMENT` for a bad budget or
///         report `struct_size`.
#[no_mangle]
pub unsafe extern "C" fn csflow_session_run_budgeted(
    session: *mut CsflowSession,
    frame1: *const super::CsflowImage,
    frame2: *const super::CsflowImage,
    output: *const super::CsflowFlowOutput,
    budget: *const CsflowBudget,
    report: *mut CsflowRunReport,
) -> CsflowStatus {
    const NAME: &str = "csflow_session_run_budgeted";
    let mut read = None;
    let status = entry(NAME, || {
        if output.is_null() {
            return Err(fail::null("output"));
        }
        let empty = super::CsflowFlowOutput {
            struct_size: 0,
            flow: std::ptr::null_mut(),
            flow_stride: 0,
            low: std::ptr::null_mut(),
            initial: std::ptr::null_mut(),
        };
        let o =
            // SAFETY: the struct pointer is NULL or a versioned struct of at least its `struct_size` (caller contract); the reader checks it before reading further.
            unsafe { read_versioned(output, "output", super::CSFLOW_FLOW_OUTPUT_SIZE_V1, empty) }?;
        let b = if budget.is_null() {
            None
        } else {
            // SAFETY: the struct pointer is NULL or a versioned struct of at least its `struct_size` (caller contract); the reader checks it before reading further.
            Some(unsafe { read_budget(budget) }?)
        };
        read = Some((o, b));
        Ok(())
    });
    let Some((output, budget)) = read else {
        return status;
    };
    let reporting = super::Reporting { budget, report };
    // SAFETY: the caller's pointers satisfy `run`'s contract, which is this entry point's.
    unsafe { super::run(NAME, session, frame1, frame2, &output, Some(reporting)) }
}

impl CsflowStreamOptions {
    fn defaults() -> CsflowStreamOptions {
        let c = Consistency::default();
        CsflowStreamOptions {
            struct_size: std::mem::size_of::<CsflowStreamOptions>(),
            warm_start: CsflowWarmStart::Off as i32,
            bidirectional: 0,
            consistency_alpha: c.alpha,
            consistency_beta: c.beta,
        }
    }

    fn to_rust(self) -> Result<StreamOptions, Fail> {
        let warm_start = match CEnum::from_value(self.warm_start) {
            Some(CsflowWarmStart::Off) => WarmStart::Off,
            Some(CsflowWarmStart::AddToInitial) => WarmStart::AddToInitial,
            Some(CsflowWarmStart::ReplaceInitial) => WarmStart::ReplaceInitial,
            None => {
                return Err(unknown_value::<CsflowWarmStart>(
                    "warm_start",
                    self.warm_start,
                ))
            }
        };
        let bidirectional = match self.bidirectional {
            0 => false,
            1 => true,
            v => {
                return Err(fail::invalid(format!(
                    "stream_options.bidirectional is {v}: give 0 or 1"
                )))
            }
        };
        Ok(StreamOptions {
            warm_start,
            bidirectional,
            consistency: Consistency {
                alpha: self.consistency_alpha,
                beta: self.consistency_beta,
            },
        })
    }
}

unsafe fn read_stream_options(options: *const CsflowStreamOptions) -> Result<StreamOptions, Fail> {
    if options.is_null() {
        return CsflowStreamOptions::defaults().to_rust();
    }
    // SAFETY: the struct pointer is NULL or a versioned struct of at least its `struct_size` (caller contract); the reader checks it before reading further.
    unsafe {
        read_versioned(
            options,
            "stream_options",
            CSFLOW_STREAM_OPTIONS_SIZE_V1,
            CsflowStreamOptions::defaults(),
        )
    }?
    .to_rust()
}

/// Fills `options` with the stream defaults (no warm start, forward only, alpha 0.01, beta 0.5) and
/// sets `struct_size`.
///
/// @param options The caller's struct; every field is overwritten.
/// @return `CSFLOW_STATUS_OK`, `CSFLOW_STATUS_NULL_ARGUMENT`. Thread-safe.
#[no_mangle]
pub unsafe extern "C" fn csflow_stream_options_default(
    options: *mut CsflowStreamOptions,
) -> CsflowStatus {
    entry("csflow_stream_options_default", || {
        OutPtr::new(options, "options")?.write(CsflowStreamOptions::defaults());
        Ok(())
    })
}

/// Bytes of arena a stream needs (for `CsflowSessionOptions.arena` of `csflow_stream_create`): the
/// session's plus the kept frame's encodings, the previous flow and, bidirectional, the backward flow.
///
/// @param model The model the stream will use.
/// @param session_options,stream_options The options, or NULL for the defaults (arena fields ignored).
/// @param arena_size Receives the size in bytes.
/// @return `CSFLOW_STATUS_OK`, `CSFLOW_STATUS_NULL_ARGUMENT`, `CSFLOW_STATUS_INVALID_ARGUMENT`,
///         `CSFLOW_STATUS_UNSUPPORTED`, as `csflow_session_arena_size`. Thread-safe.
#[no_mangle]
pub unsafe extern "C" fn csflow_stream_arena_size(
    model: *const CsflowModel,
    session_options: *const CsflowSessionOptions,
    stream_options: *const CsflowStreamOptions,
    arena_size: *mut usize,
) -> CsflowStatus {
    entry("csflow_stream_arena_size", || {
        // SAFETY: the struct pointer is NULL or a versioned struct of at least its `struct_size` (caller contract); the reader checks it before reading further.
        let model = unsafe { util::as_ref(model, "model") }?;
        let out = OutPtr::new(arena_size, "arena_size")?;
        // SAFETY: the struct pointer is NULL or a versioned struct of at least its `struct_size` (caller contract); the reader checks it before reading further.
        let mut o = unsafe { read_options(session_options) }?;
        o.arena = std::ptr::null_mut();
        o.arena_size = 0;
        // SAFETY: the struct pointer is NULL or a versioned struct of at least its `struct_size` (caller contract); the reader checks it before reading further.
        let stream = unsafe { read_stream_options(stream_options) }?;
        // SAFETY: the options' `cpu_cores` are the caller's to keep readable for the call.
        out.write(stream.arena_bytes_for(&unsafe { o.to_rust() }?, &model.model)?);
        Ok(())
    })
}

/// Creates a stream: a session (as `csflow_session_create`) whose memory also holds the last pushed
/// frame's encodings. Pushing frames allocates nothing.
///
/// @param model The model; the stream keeps its own reference.
/// @param session_options Session options, or NULL for the defaults; a caller arena must hold
///        `csflow_stream_arena_size` bytes and outlive the stream.
/// @param stream_options Stream options, or NULL for the defaults. Both read during the call only.
/// @param stream Receives the stream (release with `csflow_stream_free`); NULL on failure.
/// @return The statuses of `csflow_session_create`, and `CSFLOW_STATUS_INVALID_ARGUMENT` for bad
///         stream options (unknown warm start, bidirectional not 0/1, negative or non-finite alpha,
///         beta). Thread-safe.
#[no_mangle]
pub unsafe extern "C" fn csflow_stream_create(
    model: *const CsflowModel,
    session_options: *const CsflowSessionOptions,
    stream_options: *const CsflowStreamOptions,
    stream: *mut *mut CsflowStream,
) -> CsflowStatus {
    entry("csflow_stream_create", || {
        let out = OutPtr::new_nulled(stream, "stream")?;
        // SAFETY: the struct pointer is NULL or a versioned struct of at least its `struct_size` (caller contract); the reader checks it before reading further.
        let model = unsafe { util::as_ref(model, "model") }?;
        // SAFETY: the struct pointer is NULL or a versioned struct of at least its `struct_size` (caller contract); the reader checks it before reading further.
        let o = unsafe { read_options(session_options) }?;
        // SAFETY: the options' `cpu_cores` are the caller's to keep readable for the call.
        let session = unsafe { o.to_rust() }?;
        // SAFETY: the struct pointer is NULL or a versioned struct of at least its `struct_size` (caller contract); the reader checks it before reading further.
        let options = unsafe { read_stream_options(stream_options) }?;
        // SAFETY: the caller keeps a named arena alive until csflow_stream_free.
        let inner = match unsafe { caller_arena(&o) }? {
            None => Stream::new(&model.model, session, options)?,
            Some(arena) => Stream::with_arena(&model.model, session, options, arena)?,
        };
        out.write(Box::into_raw(Box::new(CsflowStream {
            state: Guarded::new(StreamState {
                stream: inner,
                poisoned: None,
            }),
        })));
        Ok(())
    })
}

/// Releases a stream, its session and threads.
///
/// @param stream From `csflow_stream_create`, or NULL (nothing happens). Not to be used afterwards.
#[no_mangle]
pub unsafe extern "C" fn csflow_stream_free(stream: *mut CsflowStream) {
    if !stream.is_null() {
        // SAFETY: `stream` came from Box::into_raw in csflow_stream_create, released once.
        let _ = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            // SAFETY: `stream` came from Box::into_raw in csflow_stream_create and is released once (caller contract).
            drop(unsafe { Box::from_raw(stream) })
        }));
    }
}

/// Sets the budget of every later push (each direction of a pair gets the whole budget).
///
/// @param stream The stream. @param budget The limits; NULL lifts them.
/// @return As `csflow_session_set_budget`.
#[no_mangle]
pub unsafe extern "C" fn csflow_stream_set_budget(
    stream: *mut CsflowStream,
    budget: *const CsflowBudget,
) -> CsflowStatus {
    entry("csflow_stream_set_budget", || {
        // SAFETY: a live stream (caller contract); its state is reached only through `enter`.
        let mut s = unsafe { util::as_ref(stream.cast_const(), "stream") }?
            .state
            .enter("stream")?;
        // SAFETY: the struct pointer is NULL or a versioned struct of at least its `struct_size` (caller contract); the reader checks it before reading further.
        let budget = unsafe { read_budget(budget) }?;
        Ok(s.stream.session_mut().set_budget(budget)?)
    })
}

/// Forgets the kept frame (scene cut, camera switch, new frame size): the next push starts anew.
///
/// @param stream The stream.
/// @return `CSFLOW_STATUS_OK`, `CSFLOW_STATUS_NULL_ARGUMENT`.
#[no_mangle]
pub unsafe extern "C" fn csflow_stream_reset(stream: *mut CsflowStream) -> CsflowStatus {
    entry("csflow_stream_reset", || {
        // SAFETY: a live handle or NULL (caller contract).
        unsafe { util::as_ref(stream.cast_const(), "stream") }?
            .state
            .enter("stream")?
            .stream
            .reset();
        Ok(())
    })
}

/// A plane of `height` rows of `row` elements of `T`, `stride` bytes apart, at `ptr`.
unsafe fn plane<T>(
    ptr: *mut T,
    stride: usize,
    row: usize,
    height: usize,
    what: &str,
) -> Result<Option<PlaneMut<'static, T>>, Fail> {
    if ptr.is_null() {
        return Ok(None);
    }
    let size = std::mem::size_of::<T>();
    if !stride.is_multiple_of(size) || stride < row * size {
        return Err(fail::invalid(format!(
            "{what}_stride {stride} bytes must be a multiple of {size} and at least {} (a row)",
            row * size
        )));
    }
    if !(ptr as usize).is_multiple_of(std::mem::align_of::<T>()) {
        return Err(fail::invalid(format!(
            "{what} buffer {ptr:?} is misaligned"
        )));
    }
    let len = (height - 1)
        .checked_mul(stride / size)
        .and_then(|n| n.checked_add(row))
        .filter(|&n| n <= isize::MAX as usize / size)
        .ok_or_else(|| fail::invalid(format!("{height} {what} rows of {stride} bytes overflow")))?;
    // SAFETY: the caller guarantees this many writable elements, aliasing nothing else of the call.
    let data = unsafe { std::slice::from_raw_parts_mut(ptr, len) };
    Ok(Some(PlaneMut {
        data,
        stride: stride / size,
    }))
}

/// Pushes the next frame. If the stream holds a previous frame, writes the flow from it to `frame`
/// (and, bidirectional, the backward flow and validity) and keeps `frame` for the next push; the
/// first frame after creation or reset is only kept. Without warm start the flow is bit-identical
/// to `csflow_session_run(previous, frame)` with the same options. Allocates nothing.
///
/// @param stream The stream (one thread at a time).
/// @param frame The new frame: at most the session's maximum size, at least 121x121, the size of the
///        kept frame (reset the stream to change it). Read during the call only.
/// @param output Where to write (see `CsflowStreamOutput`); may be NULL only when the stream holds
///        no frame. Read during the call only.
/// @param report Optional (NULL): receives what the push did; `struct_size` set by the caller.
/// @return `CSFLOW_STATUS_OK`; `CSFLOW_STATUS_NULL_ARGUMENT` (NULL stream, frame, its data, output
///         when a flow is due, or `flow`); `CSFLOW_STATUS_INVALID_ARGUMENT` (frame size differs from
///         the kept frame's — the message names both, the stream is unchanged —, bad strides or
///         `struct_size`, backward or validity on a forward-only stream); `CSFLOW_STATUS_SIZE_EXCEEDS_PLAN`;
///         `CSFLOW_STATUS_UNSUPPORTED` (unknown non-zero output fields); `CSFLOW_STATUS_INTERNAL`
///         (caught panic: the stream is then poisoned); `CSFLOW_STATUS_SESSION_POISONED`.
#[no_mangle]
pub unsafe extern "C" fn csflow_stream_push(
    stream: *mut CsflowStream,
    frame: *const super::CsflowImage,
    output: *const CsflowStreamOutput,
    report: *mut CsflowStreamReport,
) -> CsflowStatus {
    entry("csflow_stream_push", || {
        // SAFETY: a live stream (caller contract); its state is reached only through `enter`.
        let mut s = unsafe { util::as_ref(stream.cast_const(), "stream") }?
            .state
            .enter("stream")?;
        if let Some(why) = &s.poisoned {
            return Err(Fail::new(
                CsflowStatus::SessionPoisoned,
                format!("the stream is poisoned by a panic in an earlier push ({why}); free it and create a new one"),
            ));
        }
        // SAFETY: the descriptor is checked by its reader per its contract.
        let f = unsafe { FrameDesc::read(frame, "frame") }?;
        let image = f.image()?;
        let (w, h) = (f.width, f.height);
        let empty = CsflowStreamOutput {
            struct_size: 0,
            flow: std::ptr::null_mut(),
            flow_stride: 0,
            low: std::ptr::null_mut(),
            initial: std::ptr::null_mut(),
            backward: std::ptr::null_mut(),
            backward_stride: 0,
            validity: std::ptr::null_mut(),
            validity_stride: 0,
        };
        let o = match (output.is_null(), s.stream.has_previous()) {
            (true, true) => return Err(fail::null("output")),
            (true, false) => empty,
            (false, _) => {
                // SAFETY: the struct pointer is NULL or a versioned struct of at least its `struct_size` (caller contract); the reader checks it before reading further.
                unsafe { read_versioned(output, "output", CSFLOW_STREAM_OUTPUT_SIZE_V1, empty) }?
            }
        };
        if !report.is_null() {
            // SAFETY: the struct pointer is NULL or a versioned struct of at least its `struct_size` (caller contract); the reader checks it before reading further.
            unsafe {
                write_versioned(report, "report", CSFLOW_STREAM_REPORT_SIZE_V1, no_report())
            }?;
        }
        // A first frame needs no output; a placeholder flow keeps the Rust call uniform.
        let mut placeholder = [0f32; 0];
        let flow: &mut [f32] = if o.flow.is_null() && output.is_null() {
            &mut placeholder
        } else {
            // SAFETY: pointer, stride and length are checked against the frame size; the caller guarantees the buffer for the call.
            unsafe { util::flow_slice(o.flow, o.flow_stride, w, h) }?
        };
        let low_len = 2 * w.div_ceil(8) * h.div_ceil(8);
        let mut out = StreamOutput {
            flow: FlowOutput {
                stride: o.flow_stride / 4,
                flow,
                // SAFETY: pointer, stride and length are checked against the frame size; the caller guarantees the buffer for the call.
                low: unsafe { util::optional_slice(o.low, low_len, "output.low") }?,
                // SAFETY: pointer, stride and length are checked against the frame size; the caller guarantees the buffer for the call.
                initial: unsafe { util::optional_slice(o.initial, low_len, "output.initial") }?,
            },
            // SAFETY: pointer, stride and length are checked against the frame size; the caller guarantees the buffer for the call.
            backward: unsafe { plane(o.backward, o.backward_stride, 2 * w, h, "backward") }?,
            // SAFETY: pointer, stride and length are checked against the frame size; the caller guarantees the buffer for the call.
            validity: unsafe { plane(o.validity, o.validity_stride, w, h, "validity") }?,
        };
        let inner = &mut s.stream;
        let result = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            inner.push(&image, &mut out)
        }));
        let pushed = match result {
            Ok(r) => r?,
            Err(payload) => {
                let why = util::panic_message(&*payload);
                s.poisoned = Some(why.clone());
                return Err(Fail::new(
                    CsflowStatus::Internal,
                    format!("panic in the engine: {why}; the stream is now poisoned"),
                ));
            }
        };
        if !report.is_null() {
            let value = stream_report(pushed);
            // SAFETY: the struct pointer is NULL or a versioned struct of at least its `struct_size` (caller contract); the reader checks it before reading further.
            unsafe { write_versioned(report, "report", CSFLOW_STREAM_REPORT_SIZE_V1, value) }?;
        }
        Ok(())
    })
}

fn no_report() -> CsflowStreamReport {
    CsflowStreamReport {
        struct_size: 0,
        has_flow: 0,
        has_backward: 0,
        iterations: 0,
        stop_reason: 0,
        iteration_time_ns: 0,
        backward_iterations: 0,
        backward_stop_reason: 0,
        backward_iteration_time_ns: 0,
    }
}

fn stream_report(pushed: Option<PairReport>) -> CsflowStreamReport {
    let Some(pair) = pushed else {
        return no_report();
    };
    let count = |n: usize| u32::try_from(n).unwrap_or(u32::MAX);
    let back = pair.backward.unwrap_or_default();
    CsflowStreamReport {
        has_flow: 1,
        has_backward: u32::from(pair.backward.is_some()),
        iterations: count(pair.forward.iterations),
        stop_reason: stop_value(pair.forward.stop),
        iteration_time_ns: nanos(pair.forward.iteration_time),
        backward_iterations: count(back.iterations),
        backward_stop_reason: stop_value(back.stop),
        backward_iteration_time_ns: nanos(back.iteration_time),
        ..no_report()
    }
}

//! A session: one camera's worth of planned memory, a thread pool and the options it was made with.

use crate::budget::{Budget, RunReport};
use crate::error::{invalid, Error, Result};
use crate::kernels::IsaToken;
use crate::limits::{MAX_ITERS, MAX_SIDE, MAX_THREADS};
use crate::model::csflow::{Job, Plan, BAND_ENCODERS_ABOVE};
use crate::model::ctx::Ctx;
use crate::model::padding::{PadMode, Padding};
use crate::model::quant::Observer;
use crate::profile::{StageClock, StageTimes};
use crate::threads::{self, CpuSet, WorkerPriority};
use crate::yuv::{Coefficients, YuvEncoding};
use crate::{Image, Isa, Model, NetRef, Precision};
use rayon::prelude::*;
use std::panic::{self, AssertUnwindSafe};
use std::sync::atomic::{AtomicU8, Ordering};
use std::sync::mpsc::{sync_channel, Receiver, SyncSender};
use std::sync::{Arc, Mutex};

/// Smallest padded side: the 4th pyramid level needs a grid of at least 2 cells (16 at 1/8 scale).
pub const MIN_PADDED_SIDE: usize = 128;

mod stream;
pub use stream::{Stream, StreamOptions, StreamOutput};

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct SessionOptions {
    /// Largest frame the session accepts (each side at most [`MAX_SIDE`]); memory is planned for it.
    pub max_width: usize,
    pub max_height: usize,
    /// Refinement iterations per frame, at most [`MAX_ITERS`]; 0 takes the model's default.
    pub iters: usize,
    /// Worker threads, at most [`MAX_THREADS`]; 0 uses every core.
    pub threads: usize,
    pub pad_mode: PadMode,
    pub precision: Precision,
    /// Widest instruction set to use (also lowered by `CSFLOW_MAX_ISA`); `None` = what the CPU has.
    pub max_isa: Option<Isa>,
    /// How YUV frames (NV12, I420, YUYV, ...) are converted to RGB. Default BT.601, limited range.
    pub yuv: YuvEncoding,
    /// CPUs the worker threads may run on; `None` inherits the creating thread's (see `threads`).
    pub affinity: Option<CpuSet>,
    /// Scheduling of the worker threads; `None` inherits the creating thread's.
    pub priority: Option<WorkerPriority>,
    /// Whether the encoders may trade time for memory at large frames.
    pub encoder_bands: EncoderBands,
}

/// Whether a session's encoders run their half-resolution residual blocks in row bands, holding one
/// half-resolution tensor instead of two. Results are the same bit for bit either way.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum EncoderBands {
    /// In bands where an encoder's half-resolution buffer would exceed 64 MiB and banding saves
    /// memory: f32 frames from about a million padded pixels, f16 from two, int8 from four. At
    /// 1920×1080 in f32 the arena is 244 instead of 324 MiB, and the encoders do 43% more work
    /// (about 1.7 s a frame on 2 AVX2 cores): the feature encoder computes its half-resolution
    /// convolutions again for the instance norms' statistics.
    #[default]
    Auto,
    /// Never: whole tensors, the fastest encoders.
    Never,
}

impl Default for SessionOptions {
    fn default() -> Self {
        SessionOptions {
            max_width: 1024,
            max_height: 440,
            iters: 0,
            threads: 0,
            pad_mode: PadMode::Sintel,
            precision: Precision::F32,
            max_isa: None,
            yuv: YuvEncoding::default(),
            affinity: None,
            priority: None,
            encoder_bands: EncoderBands::Auto,
        }
    }
}

impl SessionOptions {
    /// Checks every option against its bound, so that planning arithmetic cannot overflow.
    fn validate(&self) -> Result<()> {
        let (w, h) = (self.max_width, self.max_height);
        if w == 0 || h == 0 || w > MAX_SIDE || h > MAX_SIDE {
            return Err(invalid(format!(
                "max size {w}x{h}: each side must be in 1..={MAX_SIDE}"
            )));
        }
        if self.iters > MAX_ITERS {
            return Err(invalid(format!(
                "iters {} is more than the maximum {MAX_ITERS}",
                self.iters
            )));
        }
        if self.threads > MAX_THREADS {
            return Err(invalid(format!(
                "threads {} is more than the maximum {MAX_THREADS}",
                self.threads
            )));
        }
        Ok(())
    }

    fn plan(&self) -> Result<Plan> {
        self.validate()?;
        let pad = Padding::new(self.max_height, self.max_width, PadMode::Sintel);
        Ok(Plan {
            height: pad.height.max(MIN_PADDED_SIDE),
            width: pad.width.max(MIN_PADDED_SIDE),
            band_encoders_above: match self.encoder_bands {
                EncoderBands::Auto => BAND_ENCODERS_ABOVE,
                EncoderBands::Never => usize::MAX,
            },
        })
    }

    /// Bytes of arena a session with these options needs with any model: an int8 model whose
    /// calibration keeps the feature encoder in float needs more than one that does not
    /// (`arena_bytes_for` gives a model's own figure).
    pub fn arena_bytes(&self) -> Result<usize> {
        bytes(self.arena_words(None)?)
    }

    /// Bytes of arena a session with these options needs with `model`.
    pub fn arena_bytes_for(&self, model: &Model) -> Result<usize> {
        bytes(self.arena_words(Some(model))?)
    }

    /// Words of the arena with `model`, or (`None`) with any model: then with room for an f32 feature
    /// encoder in int8 (see `Plan::arena_words`).
    pub(crate) fn arena_words(&self, model: Option<&Model>) -> Result<usize> {
        self.plan_words(model, self.plan()?)
    }

    /// `arena_words` with `plan`.
    fn plan_words(&self, model: Option<&Model>, plan: Plan) -> Result<usize> {
        let float_features = match model {
            Some(model) => model.net(self.precision)?.float_features(),
            None => self.precision == Precision::Int8,
        };
        Ok(match self.precision {
            Precision::F32 => plan.arena_words::<f32>(float_features),
            Precision::F16 => plan.arena_words::<half::f16>(float_features),
            Precision::Int8 => plan.arena_words::<u8>(float_features),
        })
    }
}

fn bytes(words: usize) -> Result<usize> {
    words
        .checked_mul(std::mem::size_of::<f32>())
        .filter(|&b| b <= isize::MAX as usize)
        .ok_or_else(|| Error::OutOfMemory("the arena would exceed the address space".into()))
}

enum Memory<'a> {
    Owned(Vec<f32>),
    Borrowed(&'a mut [f32]),
}

/// Where a session writes a frame's results.
pub struct FlowOutput<'a> {
    /// Full-resolution flow, interleaved (u, v) in pixels, `stride` floats per row (≥ 2·width).
    pub flow: &'a mut [f32],
    pub stride: usize,
    /// Optional final flow on the padded 1/8 grid (`⌈h/8⌉·⌈w/8⌉ × 2`, in 1/8-scale pixels).
    pub low: Option<&'a mut [f32]>,
    /// Optional CRI initial flow V0 on the same grid.
    pub initial: Option<&'a mut [f32]>,
}

impl<'a> FlowOutput<'a> {
    /// Rows packed back to back.
    pub fn dense(flow: &'a mut [f32], width: usize) -> FlowOutput<'a> {
        FlowOutput {
            flow,
            stride: 2 * width,
            low: None,
            initial: None,
        }
    }
}

/// One camera's worth of planned memory and worker threads. `Send` (it may move between threads) but
/// not `Sync`: `run` takes `&mut self`, so the compiler rules out two runs at once; a
/// [`CancelHandle`] is how another thread reaches a running session.
pub struct Session<'a> {
    model: Model,
    options: SessionOptions,
    iters: usize,
    isa: IsaToken,
    plan: Plan,
    driver: Driver,
    memory: Memory<'a>,
    /// The network's part of the arena (a stream keeps its own buffers after it).
    net_words: usize,
    budget: Budget,
    control: Arc<RunControl>,
    /// The message of the engine panic that poisoned the session, if one did.
    poisoned: Option<String>,
    /// Test hook (`testing::panic_on_next_run`): the next run panics on the worker.
    pub(crate) panic_next_run: bool,
    /// Per-stage counters, written by runs while `stage_timing` is on.
    clock: StageClock,
    stage_timing: bool,
}

/// Whether a run is in progress and whether it was asked to stop. One atomic, so that a cancel can
/// only ever hit the run in progress: one that arrives between runs finds no run and does nothing.
struct RunControl(AtomicU8);

const IDLE: u8 = 0;
const RUNNING: u8 = 1;
const CANCELLING: u8 = 2;

impl RunControl {
    fn cancelled(&self) -> bool {
        self.0.load(Ordering::Relaxed) == CANCELLING
    }
}

/// Stops the run in progress on a session from any thread (`Send + Sync + Clone`). The run returns
/// [`Error::Cancelled`] at its next iteration boundary (within one refinement iteration of work).
#[derive(Clone)]
pub struct CancelHandle(Arc<RunControl>);

impl CancelHandle {
    /// Asks the run in progress to stop; returns whether a run was in progress. A cancel when no run
    /// is in progress does nothing (it is not remembered for the next run).
    pub fn cancel(&self) -> bool {
        self.0
             .0
            .compare_exchange(RUNNING, CANCELLING, Ordering::Relaxed, Ordering::Relaxed)
            .is_ok()
    }
}

/// How long the worker waits on its empty inbox at start-up (see `Driver::start`).
const PRIME_WAIT: std::time::Duration = std::time::Duration::from_millis(2);

/// A frame's work, borrowed from the stack of `Session::run` for the duration of the call.
struct Task(*mut (dyn FnMut() + Send + 'static));

// SAFETY: the pointee is `Send` (the bound is in the type); `Driver::run` keeps it alive and unaliased
// until the worker has signalled completion.
unsafe impl Send for Task {}

/// Runs each frame on a worker of the session's own thread pool. Entering a rayon pool from outside
/// pushes onto its shared job queue, which allocates a block every few dozen frames; a frame that starts
/// on a worker only uses that worker's own deque, whose memory is reused. So the session parks one
/// worker in a loop that waits for frames on a bounded channel (preallocated, no allocation per message).
/// A thread other than the creator that calls `run` allocates its own wait context (48 bytes) once, on its
/// first frame.
struct Driver {
    tasks: SyncSender<Task>,
    done: Receiver<std::thread::Result<()>>,
    _pool: rayon::ThreadPool,
}

impl Driver {
    fn start(threads: usize, options: &SessionOptions) -> Result<Driver> {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .thread_name(|i| format!("csflow-{i}"))
            .build()
            .map_err(|e| Error::Internal(format!("cannot start {threads} worker threads: {e}")))?;
        // Workers start asynchronously and allocate their thread state on first run and first steal;
        // make that happen now rather than in some later frame.
        // Placement first, so that no work runs before it.
        let placed = pool.broadcast(|ctx| {
            let name = format!("csflow-{}", ctx.index());
            threads::apply(&name, options.affinity.as_ref(), options.priority)
        });
        placed.into_iter().collect::<Result<Vec<()>>>()?;
        pool.install(|| {
            (0..16 * threads)
                .into_par_iter()
                .for_each(|_| std::thread::sleep(PRIME_WAIT / 8))
        });
        let (tasks, inbox) = sync_channel::<Task>(1);
        let (outbox, done) = sync_channel(1);
        // A thread's first blocking wait allocates its wait context, and a channel's first waiter grows
        // the channel's waiter list; both are kept. The start-up handshake makes each side block once
        // on the channel it will wait on — the worker on its empty inbox (with a timeout: no task can
        // arrive before it says it is ready), this thread on the reply — so frames allocate nothing.
        pool.spawn(move || {
            let _ = inbox.recv_timeout(PRIME_WAIT);
            if outbox.send(Ok(())).is_err() {
                return;
            }
            while let Ok(Task(work)) = inbox.recv() {
                // SAFETY: see `Driver::run`, which blocks until this reply arrives.
                let result = panic::catch_unwind(AssertUnwindSafe(|| unsafe { (*work)() }));
                if outbox.send(result).is_err() {
                    break;
                }
            }
        });
        match done.recv() {
            Ok(Ok(())) => Ok(Driver {
                tasks,
                done,
                _pool: pool,
            }),
            _ => Err(Error::Internal(
                "the session's worker thread did not start".into(),
            )),
        }
    }

    /// Runs `work` on the pool and waits for it; a panic inside is returned, not propagated.
    fn run(&self, work: &mut (dyn FnMut() + Send)) -> std::thread::Result<()> {
        // SAFETY: only the lifetime is erased. The worker dereferences the pointer before it sends the
        // reply this function waits for, and nothing else touches `work` meanwhile.
        let task = unsafe {
            std::mem::transmute::<*mut (dyn FnMut() + Send + '_), *mut (dyn FnMut() + Send + 'static)>(
                work,
            )
        };
        let lost = || -> std::thread::Result<()> {
            Err(Box::new("the session's worker thread has stopped"))
        };
        if self.tasks.send(Task(task)).is_err() {
            return lost();
        }
        self.done.recv().unwrap_or_else(|_| lost())
    }
}

impl Session<'static> {
    /// A session owning its arena (allocated here, once).
    pub fn new(model: &Model, options: SessionOptions) -> Result<Session<'static>> {
        Session::new_with_extra(model, options, 0)
    }

    /// A session owning an arena with `extra` words after the network's.
    pub(crate) fn new_with_extra(
        model: &Model,
        options: SessionOptions,
        extra: usize,
    ) -> Result<Session<'static>> {
        Session::owning(model, options, options.plan()?, extra)
    }

    /// A session for observing the quantization points (calibration, error reports), which need
    /// the encoders' whole tensors: its plan never runs them in bands (`Plan::bands_encoders`).
    pub(crate) fn observing(model: &Model, options: SessionOptions) -> Result<Session<'static>> {
        let plan = Plan {
            band_encoders_above: usize::MAX,
            ..options.plan()?
        };
        Session::owning(model, options, plan, 0)
    }

    /// A session owning an arena for `plan` with `extra` words after the network's.
    fn owning(
        model: &Model,
        options: SessionOptions,
        plan: Plan,
        extra: usize,
    ) -> Result<Session<'static>> {
        let bytes = options
            .plan_words(Some(model), plan)?
            .checked_add(extra)
            .and_then(|w| w.checked_mul(4))
            .filter(|&b| b <= isize::MAX as usize)
            .ok_or_else(|| Error::OutOfMemory("the arena would exceed the address space".into()))?;
        let len = bytes / 4;
        let mut arena = Vec::new();
        arena.try_reserve_exact(len).map_err(|_| {
            Error::OutOfMemory(format!("cannot allocate a {} MiB arena", bytes >> 20))
        })?;
        arena.resize(len, 0.0);
        Session::build(model, options, plan, Memory::Owned(arena))
    }
}

/// What the stream module needs of a session: its memory beyond the network's, and a way to run
/// work on its worker with everything a frame uses.
pub(crate) struct Run<'r> {
    pub net: NetRef<'r>,
    pub ctx: Ctx<'r>,
    pub plan: &'r Plan,
    pub iters: usize,
    pub budget: Budget,
    pub arena: &'r mut [f32],
    pub extra: &'r mut [f32],
}

impl<'a> Session<'a> {
    /// A session working in caller-owned memory of at least `options.arena_bytes()` bytes.
    pub fn with_arena(
        model: &Model,
        options: SessionOptions,
        arena: &'a mut [f32],
    ) -> Result<Session<'a>> {
        Session::with_arena_extra(model, options, arena, 0)
    }

    /// `with_arena` for an arena with `extra` words after the network's.
    pub(crate) fn with_arena_extra(
        model: &Model,
        options: SessionOptions,
        arena: &'a mut [f32],
        extra: usize,
    ) -> Result<Session<'a>> {
        let needed = options.arena_words(Some(model))? + extra;
        if arena.len() < needed {
            return Err(invalid(format!(
                "arena holds {} bytes, the session needs {}",
                arena.len() * 4,
                needed * 4
            )));
        }
        Session::build(model, options, options.plan()?, Memory::Borrowed(arena))
    }

    fn build(
        model: &Model,
        options: SessionOptions,
        plan: Plan,
        memory: Memory<'a>,
    ) -> Result<Session<'a>> {
        options.validate()?;
        let isa = IsaToken::resolve(options.max_isa).map_err(invalid)?;
        let threads = if options.threads == 0 {
            std::thread::available_parallelism().map_or(1, |n| n.get().min(MAX_THREADS))
        } else {
            options.threads
        };
        if options.affinity.is_some_and(|set| set.is_empty()) {
            return Err(invalid("the CPU affinity set is empty"));
        }
        if let Some(p) = options.priority {
            p.check()?;
        }
        let driver = Driver::start(threads, &options)?;
        let iters = if options.iters == 0 {
            model.info().default_iters
        } else {
            options.iters
        };
        Ok(Session {
            model: model.clone(),
            options,
            iters,
            isa,
            plan,
            driver,
            memory,
            net_words: options.plan_words(Some(model), plan)?,
            budget: Budget::default(),
            control: Arc::new(RunControl(AtomicU8::new(IDLE))),
            poisoned: None,
            panic_next_run: false,
            clock: StageClock::default(),
            stage_timing: false,
        })
    }

    /// A handle that stops this session's run in progress from another thread.
    pub fn cancel_handle(&self) -> CancelHandle {
        CancelHandle(self.control.clone())
    }

    pub fn options(&self) -> &SessionOptions {
        &self.options
    }

    /// The instruction set the kernels use.
    pub fn isa(&self) -> Isa {
        self.isa.isa()
    }

    pub fn iters(&self) -> usize {
        self.iters
    }

    /// Bytes of the network's arena (`SessionOptions::arena_bytes_for` its model).
    pub fn arena_bytes(&self) -> usize {
        self.net_words * std::mem::size_of::<f32>()
    }

    /// Computes the flow from `frame1` to `frame2` (same size, at most the planned size), within the
    /// session's budget (none by default). Allocates nothing.
    pub fn run(&mut self, frame1: &Image, frame2: &Image, out: &mut FlowOutput) -> Result<()> {
        self.run_observed(frame1, frame2, out, None).map(|_| ())
    }

    /// `run`, saying how many iterations ran and why they stopped.
    pub fn run_reported(
        &mut self,
        frame1: &Image,
        frame2: &Image,
        out: &mut FlowOutput,
    ) -> Result<RunReport> {
        self.run_observed(frame1, frame2, out, None)
    }

    /// Limits every later frame's iterations (`Budget::default()` lifts them).
    pub fn set_budget(&mut self, budget: Budget) -> Result<()> {
        if let Some(t) = budget.converge_below {
            if !(t.is_finite() && t >= 0.0) {
                return Err(invalid(format!(
                    "convergence threshold {t} must be a finite non-negative number"
                )));
            }
        }
        self.budget = budget;
        Ok(())
    }

    pub fn budget(&self) -> Budget {
        self.budget
    }

    /// Turns per-stage timing of later runs on or off (off by default; on, a run costs a few
    /// clock reads and atomic additions more, and still allocates nothing).
    pub fn set_stage_timing(&mut self, on: bool) {
        self.stage_timing = on;
    }

    /// Where the last run's time went, stage by stage; all zero unless stage timing was on for it.
    pub fn stage_times(&self) -> StageTimes {
        self.clock.snapshot()
    }

    /// Runs `work` on the session's worker with the frame's network, memory and limits.
    pub(crate) fn execute<R: Send>(
        &mut self,
        observer: Option<&dyn Observer>,
        work: impl FnOnce(Run) -> R + Send,
    ) -> Result<R> {
        let arena = match &mut self.memory {
            Memory::Owned(v) => v.as_mut_slice(),
            Memory::Borrowed(s) => &mut **s,
        };
        if let Some(why) = &self.poisoned {
            return Err(Error::SessionPoisoned(format!(
                "the session is poisoned by a panic in an earlier run ({why}); drop it and create a new one"
            )));
        }
        let (arena, extra) = arena.split_at_mut(self.net_words);
        // The transformed convolutions' scratch is the end of the network's part (`Ctx::kernel_scratch`).
        let (arena, kernel_words) =
            arena.split_at_mut(self.net_words - Plan::kernel_scratch_words());
        let net = self.model.net(self.options.precision)?;
        let control = &*self.control;
        let cancelled = || control.cancelled();
        let (isa, yuv) = (self.isa, Coefficients::of(self.options.yuv));
        let (plan, iters, budget) = (&self.plan, self.iters, self.budget);
        let panic_now = std::mem::take(&mut self.panic_next_run);
        let (clock, timing) = (&self.clock, self.stage_timing);
        clock.reset();
        let mut work = Some(work);
        let mut result = None;
        let mut task = || {
            if panic_now {
                panic!("test-induced panic (csflow::testing::panic_on_next_run)");
            }
            if let Some(work) = work.take() {
                let kernel_scratch = Mutex::new(&mut *kernel_words);
                result = Some(work(Run {
                    net,
                    ctx: Ctx {
                        isa,
                        yuv,
                        cancelled: &cancelled,
                        observer,
                        clock: timing.then_some(clock),
                        kernel_scratch: &kernel_scratch,
                    },
                    plan,
                    iters,
                    budget,
                    arena,
                    extra,
                }));
            }
        };
        control.0.store(RUNNING, Ordering::Relaxed);
        let ran = self.driver.run(&mut task);
        // A run asked to stop is reported as cancelled, whether or not its loop had ended.
        let was_cancelled = control.0.swap(IDLE, Ordering::Relaxed) == CANCELLING;
        if let Err(panic) = ran {
            let what = panic
                .downcast_ref::<&str>()
                .copied()
                .or_else(|| panic.downcast_ref::<String>().map(String::as_str))
                .unwrap_or("unknown panic");
            self.poisoned = Some(what.to_string());
            return Err(Error::Internal(format!(
                "panic in the engine: {what}; the session is now poisoned"
            )));
        }
        if was_cancelled {
            return Err(Error::Cancelled(
                "the run was cancelled; its outputs are unspecified".into(),
            ));
        }
        result.ok_or_else(|| Error::Internal("the session's worker skipped a frame".into()))
    }

    /// `run`, showing the tensor at every quantization point to `observer`.
    pub(crate) fn run_observed(
        &mut self,
        frame1: &Image,
        frame2: &Image,
        out: &mut FlowOutput,
        observer: Option<&dyn Observer>,
    ) -> Result<RunReport> {
        self.check(frame1, frame2, out)?;
        let pad = self.options.pad_mode;
        self.execute(observer, |run| {
            let job = Job {
                frame1,
                frame2,
                pad,
                iters: run.iters,
                flow: &mut *out.flow,
                flow_stride: out.stride,
                low: out.low.as_deref_mut(),
                initial: out.initial.as_deref_mut(),
                budget: run.budget,
            };
            match run.net {
                NetRef::F32(net) => net.run(&run.ctx, run.plan, run.arena, job),
                NetRef::F16(net) => net.run(&run.ctx, run.plan, run.arena, job),
                NetRef::Int8(net) => net.run(&run.ctx, run.plan, run.arena, job),
            }
        })
    }

    fn check(&self, frame1: &Image, frame2: &Image, out: &FlowOutput) -> Result<()> {
        frame1.validate()?;
        frame2.validate()?;
        let (w, h) = (frame1.width, frame1.height);
        if (frame2.width, frame2.height) != (w, h) {
            return Err(invalid(format!(
                "frames differ in size: {}x{} and {}x{}",
                w, h, frame2.width, frame2.height
            )));
        }
        self.check_size(w, h)?;
        self.check_output(w, h, out)
    }

    /// A frame of `w × h` fits the plan and the network.
    fn check_size(&self, w: usize, h: usize) -> Result<()> {
        if w > self.options.max_width || h > self.options.max_height {
            return Err(Error::SizeExceedsPlan(format!(
                "frame {w}x{h} is larger than the session's planned {}x{}",
                self.options.max_width, self.options.max_height
            )));
        }
        let pad = Padding::new(h, w, self.options.pad_mode);
        if pad.width < MIN_PADDED_SIDE || pad.height < MIN_PADDED_SIDE {
            return Err(invalid(format!(
                "frame {w}x{h} is too small: CSFlow's 4-level pyramid needs at least {MIN_PADDED_SIDE}x{MIN_PADDED_SIDE} after padding to a multiple of 8 (121x121 or larger)"
            )));
        }
        Ok(())
    }

    /// `out` holds the results of a `w × h` frame.
    fn check_output(&self, w: usize, h: usize, out: &FlowOutput) -> Result<()> {
        let pad = Padding::new(h, w, self.options.pad_mode);
        if out.stride < 2 * w {
            return Err(invalid(format!(
                "flow stride {} is less than 2 x width = {}",
                out.stride,
                2 * w
            )));
        }
        let needed = (h - 1) * out.stride + 2 * w;
        if out.flow.len() < needed {
            return Err(invalid(format!(
                "flow buffer holds {} floats, {w}x{h} needs {needed}",
                out.flow.len()
            )));
        }
        let low_len = 2 * (pad.width / 8) * (pad.height / 8);
        for (name, buf) in [
            ("low-resolution flow", &out.low),
            ("initial flow", &out.initial),
        ] {
            if let Some(b) = buf {
                if b.len() < low_len {
                    return Err(invalid(format!(
                        "{name} buffer holds {} floats, needs {low_len}",
                        b.len()
                    )));
                }
            }
        }
        Ok(())
    }
}

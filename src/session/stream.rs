//! Video streams: frames pushed one at a time into a session that keeps each frame's encodings.

use super::{FlowOutput, Session, SessionOptions};
use crate::error::{invalid, Result};
use crate::model::consistency::{Consistency, PlaneMut};
use crate::model::csflow::Target;
use crate::model::stream::{PairReport, PairTarget, PushJob, StreamPlan};
use crate::model::warm_start::WarmStart;
use crate::{Error, Image, Model, NetRef, Precision};

/// How a stream treats its pairs; fixed when the stream is created.
#[derive(Clone, Copy, Debug, PartialEq, Default)]
pub struct StreamOptions {
    /// Start each pair from the previous pair's flow (off: every pair is exactly `Session::run`).
    pub warm_start: WarmStart,
    /// Plan memory for, and compute, the backward flow of each pair and its consistency test.
    pub bidirectional: bool,
    pub consistency: Consistency,
}

impl StreamOptions {
    fn plan(&self, session: &SessionOptions) -> Result<StreamPlan> {
        Ok(StreamPlan {
            plan: session.plan()?,
            max_height: session.max_height,
            max_width: session.max_width,
            bidirectional: self.bidirectional,
        })
    }

    fn words(&self, session: &SessionOptions) -> Result<usize> {
        let plan = self.plan(session)?;
        Ok(match session.precision {
            Precision::F32 => plan.words::<f32>(),
            Precision::F16 => plan.words::<half::f16>(),
            Precision::Int8 => plan.words::<u8>(),
        })
    }

    /// Bytes of arena a stream with these options needs (its session's and the kept frame's) with
    /// any model (see `SessionOptions::arena_bytes`).
    pub fn arena_bytes(&self, session: &SessionOptions) -> Result<usize> {
        self.bytes(session, None)
    }

    /// `arena_bytes` with `model`.
    pub fn arena_bytes_for(&self, session: &SessionOptions, model: &Model) -> Result<usize> {
        self.bytes(session, Some(model))
    }

    fn bytes(&self, session: &SessionOptions, model: Option<&Model>) -> Result<usize> {
        Ok((session.arena_words(model)? + self.words(session)?) * std::mem::size_of::<f32>())
    }

    fn check(&self) -> Result<()> {
        let Consistency { alpha, beta } = self.consistency;
        if !(alpha.is_finite() && alpha >= 0.0 && beta.is_finite() && beta >= 0.0) {
            return Err(invalid(format!(
                "consistency alpha {alpha} and beta {beta} must be finite and non-negative"
            )));
        }
        Ok(())
    }
}

/// Where a streamed pair's results go: the forward flow (as for `Session::run`) and, in a
/// bidirectional stream, optionally the backward flow and the validity map (`VALID` = 255 where the
/// forward-backward test passes, 0 elsewhere), each with its own row stride (in elements).
pub struct StreamOutput<'a> {
    pub flow: FlowOutput<'a>,
    pub backward: Option<PlaneMut<'a, f32>>,
    pub validity: Option<PlaneMut<'a, u8>>,
}

impl<'a> StreamOutput<'a> {
    pub fn new(flow: FlowOutput<'a>) -> StreamOutput<'a> {
        StreamOutput {
            flow,
            backward: None,
            validity: None,
        }
    }
}

/// A session that takes frames one at a time; each push after the first gives the flow from the
/// previous frame to the new one, bit-identical to `Session::run(previous, new)` without warm start.
/// One thread at a time, like a session.
pub struct Stream<'a> {
    session: Session<'a>,
    options: StreamOptions,
    plan: StreamPlan,
    /// Size of the frame whose encodings are kept, if any.
    previous: Option<(usize, usize)>,
    /// The previous pair's flow is kept (for warm start).
    has_flow: bool,
}

impl Stream<'static> {
    /// A stream owning its arena (allocated here, once).
    pub fn new(
        model: &Model,
        session: SessionOptions,
        options: StreamOptions,
    ) -> Result<Stream<'static>> {
        options.check()?;
        let extra = options.words(&session)?;
        let inner = Session::new_with_extra(model, session, extra)?;
        Stream::build(inner, options)
    }
}

impl<'a> Stream<'a> {
    /// A stream working in caller memory of at least `options.arena_bytes(&session)` bytes.
    pub fn with_arena(
        model: &Model,
        session: SessionOptions,
        options: StreamOptions,
        arena: &'a mut [f32],
    ) -> Result<Stream<'a>> {
        options.check()?;
        let extra = options.words(&session)?;
        let inner = Session::with_arena_extra(model, session, arena, extra)?;
        Stream::build(inner, options)
    }

    fn build(session: Session<'a>, options: StreamOptions) -> Result<Stream<'a>> {
        let plan = options.plan(session.options())?;
        Ok(Stream {
            session,
            options,
            plan,
            previous: None,
            has_flow: false,
        })
    }

    pub fn options(&self) -> &StreamOptions {
        &self.options
    }

    /// The stream's session: its options, budget (which limits the pushes too), and pair runs, which
    /// leave the stream's kept frame alone.
    pub fn session(&self) -> &Session<'a> {
        &self.session
    }

    pub fn session_mut(&mut self) -> &mut Session<'a> {
        &mut self.session
    }

    /// Forgets the kept frame (scene cut, camera switch, new size): the next push starts a stream.
    pub fn reset(&mut self) {
        self.previous = None;
        self.has_flow = false;
    }

    /// Whether a frame is kept, so that the next push gives a flow.
    pub fn has_previous(&self) -> bool {
        self.previous.is_some()
    }

    /// Encodes `frame` and keeps it. If the stream holds a previous frame, writes the flow from it to
    /// `frame` into `out` and returns what the iterations did; the first frame after creation or
    /// `reset` writes nothing and returns `None`. A frame of another size than the kept one is an
    /// error (the stream is unchanged; `reset` first). Allocates nothing.
    pub fn push(&mut self, frame: &Image, out: &mut StreamOutput) -> Result<Option<PairReport>> {
        frame.validate()?;
        let (w, h) = (frame.width, frame.height);
        if let Some((pw, ph)) = self.previous {
            if (pw, ph) != (w, h) {
                return Err(invalid(format!(
                    "frame is {w}x{h} but the stream's previous frame is {pw}x{ph}: reset the stream before changing the size"
                )));
            }
        }
        self.session.check_size(w, h)?;
        let has_previous = self.previous.is_some();
        if has_previous {
            self.check_output(w, h, out)?;
        }
        let warm = if self.has_flow {
            self.options.warm_start
        } else {
            WarmStart::Off
        };
        let (pad, plan, options) = (self.session.options.pad_mode, self.plan, self.options);
        let result = self.session.execute(None, |run| {
            let job = PushJob {
                frame,
                pad,
                iters: run.iters,
                budget: run.budget,
                has_previous,
                warm,
                out: PairTarget {
                    forward: Target {
                        height: h,
                        width: w,
                        flow: &mut *out.flow.flow,
                        flow_stride: out.flow.stride,
                        low: out.flow.low.as_deref_mut(),
                        initial: out.flow.initial.as_deref_mut(),
                    },
                    bidirectional: options.bidirectional,
                    backward: out.backward.as_mut().map(|p| PlaneMut {
                        data: &mut *p.data,
                        stride: p.stride,
                    }),
                    validity: out.validity.as_mut().map(|p| PlaneMut {
                        data: &mut *p.data,
                        stride: p.stride,
                    }),
                    consistency: options.consistency,
                },
            };
            match run.net {
                NetRef::F32(net) => net.push(&run.ctx, &plan, run.arena, run.extra, job),
                NetRef::F16(net) => net.push(&run.ctx, &plan, run.arena, run.extra, job),
                NetRef::Int8(net) => net.push(&run.ctx, &plan, run.arena, run.extra, job),
            }
        });
        match result {
            Ok(report) => {
                self.previous = Some((w, h));
                self.has_flow = report.is_some();
                Ok(report)
            }
            Err(e) => {
                self.reset();
                Err(e)
            }
        }
    }

    fn check_output(&self, w: usize, h: usize, out: &StreamOutput) -> Result<()> {
        self.session.check_output(w, h, &out.flow)?;
        if !self.options.bidirectional && (out.backward.is_some() || out.validity.is_some()) {
            return Err(invalid(
                "backward flow and validity need a stream created with bidirectional = true",
            ));
        }
        if let Some(p) = &out.backward {
            check_plane("backward flow", p.data.len(), p.stride, 2 * w, h)?;
        }
        if let Some(p) = &out.validity {
            check_plane("validity", p.data.len(), p.stride, w, h)?;
        }
        Ok(())
    }
}

fn check_plane(name: &str, len: usize, stride: usize, row: usize, h: usize) -> Result<()> {
    if stride < row {
        return Err(invalid(format!(
            "{name} stride {stride} is less than a row of {row} elements"
        )));
    }
    let needed = (h - 1) * stride + row;
    if len < needed {
        return Err(Error::InvalidArgument(format!(
            "{name} buffer holds {len} elements, needs {needed}"
        )));
    }
    Ok(())
}

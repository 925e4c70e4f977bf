//! The latency budget of a frame's refinement: how many iterations may run, until when, and when the
//! flow counts as settled. The iterations are the only part of a frame whose length is a choice; the
//! encoders and the correlation always run in full.

use std::time::{Duration, Instant};

/// Limits on a frame's refinement iterations. The default sets none: every frame runs the session's
/// iterations, deterministically.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Budget {
    /// At most this many iterations (0: the session's count). Never more than the session's count.
    pub max_iters: usize,
    /// Wall-clock time for the iterations, from the start of the first: an iteration starts only if
    /// the slowest one so far would still end within it. The first iteration always runs, so
    /// `Duration::ZERO` gives exactly one.
    pub deadline: Option<Duration>,
    /// Stop once the mean length of an iteration's update of the 1/8-resolution flow (in 1/8-scale
    /// pixels) is below this.
    pub converge_below: Option<f32>,
}

/// Why a frame's iterations stopped.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum StopReason {
    /// All of the session's iterations ran.
    #[default]
    Completed,
    /// `Budget::max_iters` (below the session's count) was reached.
    MaxIterations,
    /// Another iteration would have overrun `Budget::deadline`.
    Deadline,
    /// The update fell below `Budget::converge_below`.
    Converged,
}

/// What a frame's refinement did.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub struct RunReport {
    pub iterations: usize,
    pub stop: StopReason,
    /// Wall-clock time of the iterations.
    pub iteration_time: Duration,
}

/// Applies a budget to one frame's iteration loop (no allocation: a few numbers and clock readings),
/// and stops it when the run is cancelled.
pub(crate) struct Governor<'c> {
    budget: Budget,
    cancelled: &'c (dyn Fn() -> bool + Sync),
    session_iters: usize,
    limit: usize,
    done: usize,
    start: Option<Instant>,
    iteration_start: Option<Instant>,
    slowest: Duration,
    spent: Duration,
}

impl<'c> Governor<'c> {
    pub fn new(
        budget: Budget,
        session_iters: usize,
        cancelled: &'c (dyn Fn() -> bool + Sync),
    ) -> Governor<'c> {
        let limit = match budget.max_iters {
            0 => session_iters,
            n => n.min(session_iters),
        };
        Governor {
            budget,
            cancelled,
            session_iters,
            limit: limit.max(1),
            done: 0,
            start: None,
            iteration_start: None,
            slowest: Duration::ZERO,
            spent: Duration::ZERO,
        }
    }

    /// Before each iteration: `None` to run it, or why the loop stops.
    pub fn before(&mut self) -> Option<StopReason> {
        if (self.cancelled)() {
            // The session reports a cancelled run as `Error::Cancelled`; this reason is never seen.
            return Some(StopReason::Completed);
        }
        let now = Instant::now();
        let start = *self.start.get_or_insert(now);
        if self.done >= self.limit {
            return Some(if self.limit < self.session_iters {
                StopReason::MaxIterations
            } else {
                StopReason::Completed
            });
        }
        if let Some(deadline) = self.budget.deadline {
            if self.done > 0 && now - start + self.slowest > deadline {
                return Some(StopReason::Deadline);
            }
        }
        self.iteration_start = Some(now);
        None
    }

    /// After each iteration, with its update of the 1/8 flow (interleaved u, v): whether it settled.
    pub fn after(&mut self, delta: &[f32]) -> Option<StopReason> {
        if let Some(started) = self.iteration_start.take() {
            let took = started.elapsed();
            self.slowest = self.slowest.max(took);
            self.spent += took;
        }
        self.done += 1;
        let threshold = self.budget.converge_below?;
        if self.done >= self.limit {
            return None;
        }
        let cells = (delta.len() / 2).max(1);
        let total: f64 = delta
            .chunks_exact(2)
            .map(|d| f64::from(d[0].hypot(d[1])))
            .sum();
        (total / (cells as f64) < f64::from(threshold)).then_some(StopReason::Converged)
    }

    pub fn report(&self, stop: StopReason) -> RunReport {
        RunReport {
            iterations: self.done,
            stop,
            iteration_time: self.spent,
        }
    }
}

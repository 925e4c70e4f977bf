//! Where a run's time goes: wall time and multiply-accumulates per stage of the network, collected
//! only when a session is asked to (`Session::set_stage_timing`), with atomics planned at session
//! creation, so that a timed run allocates nothing either.

use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::time::Instant;

/// The network's stages in the order a frame runs them.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Stage {
    /// Feature encoder on both frames, context encoder, the GRU's initial state.
    Encoders,
    /// The strip correlation module and CRI's initial flow V0.
    StripCorrelation,
    /// Pooling the correlation pyramid's levels (once per frame).
    Pyramid,
    /// The correlation lookup, every refinement iteration.
    Lookup,
    /// The update block (motion encoder, GRU, flow head), every refinement iteration.
    Update,
    /// The mask head and the convex upsampling to full resolution.
    Upsampling,
}

const STAGES: usize = 6;

impl Stage {
    pub const ALL: [Stage; STAGES] = [
        Stage::Encoders,
        Stage::StripCorrelation,
        Stage::Pyramid,
        Stage::Lookup,
        Stage::Update,
        Stage::Upsampling,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Stage::Encoders => "encoders",
            Stage::StripCorrelation => "strip correlation + CRI",
            Stage::Pyramid => "pyramid",
            Stage::Lookup => "lookup",
            Stage::Update => "update block",
            Stage::Upsampling => "mask + upsampling",
        }
    }

    fn index(self) -> usize {
        self as usize
    }
}

/// One stage's share of a run.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct StageTime {
    pub seconds: f64,
    /// Multiply-accumulates of the stage's convolutions and correlation dot products (the nominal
    /// work of the network, not counting what a fast algorithm saves).
    pub macs: u64,
    /// How often the stage ran (the refinement stages once per iteration).
    pub calls: u32,
}

/// Per-stage figures of the last run with stage timing on (see `Session::set_stage_timing`).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct StageTimes([StageTime; STAGES]);

impl StageTimes {
    pub fn get(&self, stage: Stage) -> StageTime {
        self.0[stage.index()]
    }

    pub fn iter(&self) -> impl Iterator<Item = (Stage, StageTime)> + '_ {
        Stage::ALL.iter().map(|&s| (s, self.get(s)))
    }

    pub fn total_seconds(&self) -> f64 {
        self.0.iter().map(|s| s.seconds).sum()
    }
}

/// The counters a timed run writes into (shared by the worker threads; relaxed atomics suffice, the
/// run's end synchronises them with the reader).
#[derive(Default)]
pub(crate) struct StageClock {
    nanos: [AtomicU64; STAGES],
    macs: [AtomicU64; STAGES],
    calls: [AtomicU64; STAGES],
    current: AtomicUsize,
}

impl StageClock {
    pub fn reset(&self) {
        for counter in self.nanos.iter().chain(&self.macs).chain(&self.calls) {
            counter.store(0, Ordering::Relaxed);
        }
    }

    /// Runs `work` as (part of) `stage`, adding its wall time to the stage; `first` counts a call (a
    /// stage that runs a band at a time counts its first band only).
    pub fn time_band<R>(&self, stage: Stage, first: bool, work: impl FnOnce() -> R) -> R {
        let i = stage.index();
        self.current.store(i, Ordering::Relaxed);
        let start = Instant::now();
        let result = work();
        let nanos = u64::try_from(start.elapsed().as_nanos()).unwrap_or(u64::MAX);
        self.nanos[i].fetch_add(nanos, Ordering::Relaxed);
        self.calls[i].fetch_add(first as u64, Ordering::Relaxed);
        result
    }

    /// Adds multiply-accumulates to the stage running now.
    pub fn add_macs(&self, macs: u64) {
        self.macs[self.current.load(Ordering::Relaxed)].fetch_add(macs, Ordering::Relaxed);
    }

    pub fn snapshot(&self) -> StageTimes {
        let mut times = StageTimes::default();
        for (i, t) in times.0.iter_mut().enumerate() {
            *t = StageTime {
                seconds: self.nanos[i].load(Ordering::Relaxed) as f64 * 1e-9,
                macs: self.macs[i].load(Ordering::Relaxed),
                calls: u32::try_from(self.calls[i].load(Ordering::Relaxed)).unwrap_or(u32::MAX),
            };
        }
        times
    }
}

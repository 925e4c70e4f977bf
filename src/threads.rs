//! Where and at what priority a session's worker threads run (`SessionOptions::affinity` and
//! `::priority`). The operating-system calls are in `capi::os` (the crate keeps its `unsafe` there).
//!
//! Both are applied by every worker of the session's pool before the session is returned, and a
//! refusal fails the session's creation (`Error::Unsupported` naming the worker, the request and the
//! OS error): a real-time stack that asked for pinned or prioritised workers plans its timing on them,
//! and a session that silently ran elsewhere would only show it as missed deadlines under load. A
//! caller that wants best effort retries without the option. Without these options the workers
//! inherit the affinity and scheduling of the thread that creates the session.

use crate::error::invalid;
use crate::{Error, Result};
use std::fmt;

/// A set of CPU (core) indices below [`CpuSet::CAPACITY`] (the size of Linux's `cpu_set_t`).
#[derive(Clone, Copy, PartialEq, Eq, Default)]
pub struct CpuSet {
    bits: [u64; CpuSet::CAPACITY / 64],
}

impl CpuSet {
    pub const CAPACITY: usize = 1024;

    /// The set of `cores`; an index of `CAPACITY` or more is an error.
    pub fn from_cores(cores: &[usize]) -> Result<CpuSet> {
        let mut set = CpuSet::default();
        for &core in cores {
            if core >= CpuSet::CAPACITY {
                return Err(invalid(format!(
                    "CPU {core} is out of range (CPU indices are below {})",
                    CpuSet::CAPACITY
                )));
            }
            set.bits[core / 64] |= 1 << (core % 64);
        }
        Ok(set)
    }

    pub fn contains(&self, core: usize) -> bool {
        core < CpuSet::CAPACITY && self.bits[core / 64] >> (core % 64) & 1 == 1
    }

    pub fn is_empty(&self) -> bool {
        self.bits.iter().all(|&b| b == 0)
    }

    pub fn cores(&self) -> impl Iterator<Item = usize> + '_ {
        (0..CpuSet::CAPACITY).filter(|&c| self.contains(c))
    }

    /// The CPUs the calling thread may run on.
    pub fn of_current_thread() -> Result<CpuSet> {
        crate::capi::os::current_affinity()
            .map_err(|e| Error::Unsupported(format!("cannot read the thread's CPU affinity: {e}")))
    }
}

impl fmt::Debug for CpuSet {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_set().entries(self.cores()).finish()
    }
}

/// Scheduling of the worker threads (Linux).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum WorkerPriority {
    /// Time-sharing (`SCHED_OTHER`) with this nice value, -20..=19 (lower runs first). Values below the
    /// creating thread's need `CAP_SYS_NICE` or `RLIMIT_NICE`.
    Nice(i32),
    /// Real-time `SCHED_FIFO` at priority 1..=99; needs `CAP_SYS_NICE` or `RLIMIT_RTPRIO`.
    Fifo(i32),
    /// Real-time `SCHED_RR` at priority 1..=99; same privileges as `Fifo`.
    RoundRobin(i32),
}

impl WorkerPriority {
    pub(crate) fn check(self) -> Result<()> {
        let (value, range, what) = match self {
            WorkerPriority::Nice(n) => (n, -20..=19, "nice value"),
            WorkerPriority::Fifo(p) => (p, 1..=99, "SCHED_FIFO priority"),
            WorkerPriority::RoundRobin(p) => (p, 1..=99, "SCHED_RR priority"),
        };
        if !range.contains(&value) {
            return Err(invalid(format!(
                "{what} {value} is out of range {}..={}",
                range.start(),
                range.end()
            )));
        }
        Ok(())
    }
}

/// Applies the options to the calling worker thread `name`.
pub(crate) fn apply(
    name: &str,
    affinity: Option<&CpuSet>,
    priority: Option<WorkerPriority>,
) -> Result<()> {
    if let Some(set) = affinity {
        let granted = crate::capi::os::set_affinity(set).map_err(|e| {
            Error::Unsupported(format!(
                "cannot pin worker {name} to CPUs {set:?}: {e} (are they online and in this process's cpuset?)"
            ))
        })?;
        if granted != *set {
            // Linux intersects the request with the CPUs the process may use and only fails when
            // nothing is left; a partial grant is still not what was asked.
            return Err(Error::Unsupported(format!(
                "worker {name} was to run on CPUs {set:?}, the OS allows only {granted:?} of them"
            )));
        }
    }
    if let Some(p) = priority {
        crate::capi::os::set_priority(p).map_err(|e| {
            let needs = match p {
                WorkerPriority::Nice(_) => {
                    "CAP_SYS_NICE or RLIMIT_NICE for lowering the nice value"
                }
                _ => "CAP_SYS_NICE or an RLIMIT_RTPRIO at least this priority",
            };
            Error::Unsupported(format!(
                "cannot give worker {name} {p:?}: {e} (needs {needs})"
            ))
        })?;
    }
    Ok(())
}

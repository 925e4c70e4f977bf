//! Safe wrappers of the operating-system calls that place the calling thread: CPU affinity and
//! scheduling priority, for the session's worker threads (`crate::threads`). They live here because
//! this module holds all of the crate's `unsafe`. Linux only; elsewhere every call reports
//! `ErrorKind::Unsupported`.

use crate::threads::{CpuSet, WorkerPriority};
use std::io;

#[cfg(target_os = "linux")]
fn to_os(set: &CpuSet) -> libc::cpu_set_t {
    // SAFETY: cpu_set_t is a plain bit array, for which all-zero is the empty set.
    let mut os: libc::cpu_set_t = unsafe { std::mem::zeroed() };
    for core in set.cores() {
        // SAFETY: `core` < CpuSet::CAPACITY = 1024 = the bits of cpu_set_t (CPU_SETSIZE).
        unsafe { libc::CPU_SET(core, &mut os) };
    }
    os
}

#[cfg(target_os = "linux")]
fn from_os(os: &libc::cpu_set_t) -> CpuSet {
    let cores: Vec<usize> = (0..CpuSet::CAPACITY)
        // SAFETY: every index is below CPU_SETSIZE (1024).
        .filter(|&c| unsafe { libc::CPU_ISSET(c, os) })
        .collect();
    CpuSet::from_cores(&cores).expect("indices are below CAPACITY")
}

/// The CPUs the calling thread may run on.
#[cfg(target_os = "linux")]
pub fn current_affinity() -> io::Result<CpuSet> {
    // SAFETY: as in `to_os`.
    let mut os: libc::cpu_set_t = unsafe { std::mem::zeroed() };
    // SAFETY: pid 0 is the calling thread; `os` is a writable cpu_set_t of the size passed.
    let rc = unsafe { libc::sched_getaffinity(0, std::mem::size_of_val(&os), &mut os) };
    if rc != 0 {
        return Err(io::Error::last_os_error());
    }
    Ok(from_os(&os))
}

/// Restricts the calling thread to `set`; returns the set the OS then reports (it may grant only
/// the part of `set` this process is allowed to use).
#[cfg(target_os = "linux")]
pub fn set_affinity(set: &CpuSet) -> io::Result<CpuSet> {
    let os = to_os(set);
    // SAFETY: pid 0 is the calling thread; `os` is a readable cpu_set_t of the size passed.
    let rc = unsafe { libc::sched_setaffinity(0, std::mem::size_of_val(&os), &os) };
    if rc != 0 {
        return Err(io::Error::last_os_error());
    }
    current_affinity()
}

/// Sets the scheduling policy and priority of the calling thread.
#[cfg(target_os = "linux")]
pub fn set_priority(priority: WorkerPriority) -> io::Result<()> {
    let (policy, value) = match priority {
        WorkerPriority::Nice(n) => (libc::SCHED_OTHER, n),
        WorkerPriority::Fifo(p) => (libc::SCHED_FIFO, p),
        WorkerPriority::RoundRobin(p) => (libc::SCHED_RR, p),
    };
    let param = libc::sched_param {
        sched_priority: if policy == libc::SCHED_OTHER {
            0
        } else {
            value
        },
    };
    // SAFETY: pthread_self() is the live calling thread; `param` is a valid sched_param.
    let rc = unsafe { libc::pthread_setschedparam(libc::pthread_self(), policy, &param) };
    if rc != 0 {
        return Err(io::Error::from_raw_os_error(rc));
    }
    if policy == libc::SCHED_OTHER {
        // On Linux the nice value belongs to the thread, and PRIO_PROCESS with id 0 names the
        // calling thread (setpriority(2), "BUGS").
        // SAFETY: a plain system call on the calling thread.
        let rc = unsafe { libc::setpriority(libc::PRIO_PROCESS, 0, value) };
        if rc != 0 {
            return Err(io::Error::last_os_error());
        }
    }
    Ok(())
}

#[cfg(not(target_os = "linux"))]
fn unsupported() -> io::Error {
    io::Error::new(
        io::ErrorKind::Unsupported,
        "thread affinity and priority are implemented for Linux only",
    )
}

#[cfg(not(target_os = "linux"))]
pub fn current_affinity() -> io::Result<CpuSet> {
    Err(unsupported())
}

#[cfg(not(target_os = "linux"))]
pub fn set_affinity(_: &CpuSet) -> io::Result<CpuSet> {
    Err(unsupported())
}

#[cfg(not(target_os = "linux"))]
pub fn set_priority(_: WorkerPriority) -> io::Result<()> {
    Err(unsupported())
}

//! Worker placement (`SessionOptions::affinity`, `::priority`), checked from the outside through
//! /proc: the workers (threads named `csflow-N`) run where and how they were asked to, refusals fail
//! the session's creation with a message, and results do not change. One test, so that no other
//! session's workers are alive while the threads are inspected.

use csflow::{
    CpuSet, Error, FlowOutput, Image, PixelFormat, Session, SessionOptions, WorkerPriority,
};
use std::fs;

/// (name, nice value, allowed-CPU list) of this process's threads named `csflow-*`.
fn workers() -> Vec<(String, i32, String)> {
    let mut out = Vec::new();
    for task in fs::read_dir("/proc/self/task").unwrap() {
        let dir = task.unwrap().path();
        let name = fs::read_to_string(dir.join("comm")).unwrap_or_default();
        if !name.starts_with("csflow-") {
            continue;
        }
        let stat = fs::read_to_string(dir.join("stat")).unwrap();
        // Fields after the parenthesised name; nice is field 19 (the 17th after it).
        let after = &stat[stat.rfind(')').unwrap() + 2..];
        let nice = after.split(' ').nth(16).unwrap().parse().unwrap();
        let status = fs::read_to_string(dir.join("status")).unwrap();
        let cpus = status
            .lines()
            .find_map(|l| l.strip_prefix("Cpus_allowed_list:"))
            .unwrap()
            .trim()
            .to_string();
        out.push((name.trim().to_string(), nice, cpus));
    }
    out
}

fn flow(session: &mut Session, a: &[u8], b: &[u8]) -> Vec<f32> {
    let (w, h) = (128, 128);
    let mut flow = vec![0f32; 2 * w * h];
    let fa = Image::packed(a, w, h, PixelFormat::Gray8).unwrap();
    let fb = Image::packed(b, w, h, PixelFormat::Gray8).unwrap();
    session
        .run(&fa, &fb, &mut FlowOutput::dense(&mut flow, w))
        .unwrap();
    flow
}

#[test]
fn workers_run_where_and_how_they_were_asked_to() {
    let model = csflow::Model::bundled().unwrap();
    // The first session of this process: no other csflow workers exist yet.
    let base = SessionOptions {
        max_width: 128,
        max_height: 128,
        iters: 1,
        threads: 2,
        ..Default::default()
    };
    let a: Vec<u8> = (0..128 * 128)
        .map(|i| (((i % 128) * 2) ^ (i / 128)) as u8)
        .collect();
    let b: Vec<u8> = (0..128 * 128)
        .map(|i| (((i % 128 + 1) * 2) ^ (i / 128)) as u8)
        .collect();

    let allowed = CpuSet::of_current_thread().unwrap();
    let core = allowed.cores().last().unwrap();
    let pinned = SessionOptions {
        affinity: Some(CpuSet::from_cores(&[core]).unwrap()),
        priority: Some(WorkerPriority::Nice(19)),
        ..base
    };
    let mut session = Session::new(&model, pinned).unwrap();
    let threads = workers();
    assert_eq!(threads.len(), 2, "{threads:?}");
    for (name, nice, cpus) in &threads {
        assert_eq!(
            (*nice, cpus.as_str()),
            (19, core.to_string().as_str()),
            "{name}"
        );
    }
    let pinned_flow = flow(&mut session, &a, &b);
    drop(session);
    let reference = flow(&mut Session::new(&model, base).unwrap(), &a, &b);
    assert_eq!(pinned_flow, reference);

    // Refusals name the problem and fail the creation.
    let outside = SessionOptions {
        affinity: Some(CpuSet::from_cores(&[CpuSet::CAPACITY - 1]).unwrap()),
        ..base
    };
    let err = Session::new(&model, outside).err().unwrap();
    assert!(
        matches!(&err, Error::Unsupported(m) if m.contains("cannot pin worker csflow-") && m.contains("1023")),
        "{err}"
    );
    let mut partly = allowed.cores().collect::<Vec<_>>();
    partly.push(CpuSet::CAPACITY - 1);
    let partly = SessionOptions {
        affinity: Some(CpuSet::from_cores(&partly).unwrap()),
        ..base
    };
    let err = Session::new(&model, partly).err().unwrap();
    assert!(
        matches!(&err, Error::Unsupported(m) if m.contains("the OS allows only")),
        "{err}"
    );
    for (bad, what) in [
        (WorkerPriority::Nice(20), "nice value 20"),
        (WorkerPriority::Fifo(0), "SCHED_FIFO priority 0"),
        (WorkerPriority::RoundRobin(100), "SCHED_RR priority 100"),
    ] {
        let err = Session::new(
            &model,
            SessionOptions {
                priority: Some(bad),
                ..base
            },
        )
        .err()
        .unwrap();
        assert!(
            matches!(&err, Error::InvalidArgument(m) if m.contains(what)),
            "{err}"
        );
    }
    let empty = SessionOptions {
        affinity: Some(CpuSet::default()),
        ..base
    };
    assert!(matches!(
        Session::new(&model, empty),
        Err(Error::InvalidArgument(_))
    ));
    assert!(CpuSet::from_cores(&[CpuSet::CAPACITY]).is_err());

    // Real-time scheduling needs a privilege this process may or may not have: either the workers get
    // it and compute the same flow, or creation fails saying why.
    match Session::new(
        &model,
        SessionOptions {
            priority: Some(WorkerPriority::Fifo(1)),
            ..base
        },
    ) {
        Ok(mut session) => assert_eq!(flow(&mut session, &a, &b), reference),
        Err(err) => assert!(
            matches!(&err, Error::Unsupported(m) if m.contains("Fifo(1)") && m.contains("CAP_SYS_NICE")),
            "{err}"
        ),
    }
}

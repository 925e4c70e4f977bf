//! Video streams: streamed pairs equal pair runs bit for bit, the backward flow equals the reversed
//! pair, reset and size changes, the latency budget and its reports, warm start.

mod common;
use common::*;
use csflow::{
    Budget, Error, FlowOutput, Image, Model, PixelFormat, PlaneMut, Precision, Session,
    SessionOptions, StopReason, Stream, StreamOptions, StreamOutput, WarmStart,
};
use std::time::Duration;

const W: usize = 160;
const H: usize = 128;

fn frames() -> Vec<Vec<u8>> {
    ["small_1", "small_2", "medium_1", "medium_2"]
        .iter()
        .map(|name| {
            image::open(repo(&format!("tests/fixtures/pairs/{name}.png")))
                .unwrap()
                .to_rgb8()
                .into_raw()
        })
        .collect()
}

fn image(data: &[u8]) -> Image<'_> {
    Image::packed(data, W, H, PixelFormat::Rgb8).unwrap()
}

fn options(precision: Precision, iters: usize) -> SessionOptions {
    SessionOptions {
        max_width: W,
        max_height: H,
        iters,
        threads: 2,
        precision,
        ..Default::default()
    }
}

fn pair(session: &mut Session, a: &[u8], b: &[u8]) -> (Vec<f32>, Vec<f32>) {
    let (mut flow, mut low) = (vec![0f32; 2 * W * H], vec![0f32; 2 * 20 * 16]);
    let mut out = FlowOutput {
        low: Some(&mut low),
        ..FlowOutput::dense(&mut flow, W)
    };
    session.run(&image(a), &image(b), &mut out).unwrap();
    (flow, low)
}

fn bits(v: &[f32]) -> Vec<u32> {
    v.iter().map(|x| x.to_bits()).collect()
}

#[test]
fn streamed_pairs_equal_pair_runs_in_every_precision() {
    let model = Model::bundled().unwrap();
    let frames = frames();
    for precision in [Precision::F32, Precision::F16, Precision::Int8] {
        let o = options(precision, 3);
        let mut session = Session::new(&model, o).unwrap();
        let mut stream = Stream::new(&model, o, StreamOptions::default()).unwrap();
        for (k, frame) in frames.iter().enumerate() {
            let (mut flow, mut low) = (vec![0f32; 2 * W * H], vec![0f32; 2 * 20 * 16]);
            let mut out = StreamOutput::new(FlowOutput {
                low: Some(&mut low),
                ..FlowOutput::dense(&mut flow, W)
            });
            let report = stream.push(&image(frame), &mut out).unwrap();
            if k == 0 {
                assert!(report.is_none());
                continue;
            }
            let report = report.unwrap();
            assert_eq!(report.forward.iterations, 3);
            assert_eq!(report.forward.stop, StopReason::Completed);
            assert_eq!(report.backward, None);
            let (want, want_low) = pair(&mut session, &frames[k - 1], frame);
            assert!(
                bits(&flow) == bits(&want) && bits(&low) == bits(&want_low),
                "{precision:?}: pair {k} differs from Session::run by {}",
                max_abs_diff(&flow, &want)
            );
        }
        // A pair run on the stream's own session leaves the kept frame alone.
        let last = frames.len() - 1;
        let (a, b) = (&frames[0], &frames[1]);
        let (ab, _) = pair(stream.session_mut(), a, b);
        assert_eq!(bits(&ab), bits(&pair(&mut session, a, b).0));
        let mut flow = vec![0f32; 2 * W * H];
        stream
            .push(
                &image(a),
                &mut StreamOutput::new(FlowOutput::dense(&mut flow, W)),
            )
            .unwrap();
        assert_eq!(bits(&flow), bits(&pair(&mut session, &frames[last], a).0));
    }
}

#[test]
fn backward_flow_equals_the_reversed_pair_and_validity_is_written() {
    let model = Model::bundled().unwrap();
    let frames = frames();
    for precision in [Precision::F32, Precision::Int8] {
        let o = options(precision, 2);
        let mut session = Session::new(&model, o).unwrap();
        let bidirectional = StreamOptions {
            bidirectional: true,
            ..Default::default()
        };
        let mut stream = Stream::new(&model, o, bidirectional).unwrap();
        for (k, frame) in frames.iter().enumerate().take(3) {
            let (mut flow, mut back) = (vec![0f32; 2 * W * H], vec![0f32; 2 * (W + 3) * H]);
            let mut valid = vec![7u8; (W + 5) * H];
            let mut out = StreamOutput {
                flow: FlowOutput::dense(&mut flow, W),
                backward: Some(PlaneMut {
                    data: &mut back,
                    stride: 2 * (W + 3),
                }),
                validity: Some(PlaneMut {
                    data: &mut valid,
                    stride: W + 5,
                }),
            };
            let report = stream.push(&image(frame), &mut out).unwrap();
            if k == 0 {
                continue;
            }
            assert_eq!(report.unwrap().backward.unwrap().iterations, 2);
            let (forward, _) = pair(&mut session, &frames[k - 1], frame);
            let (backward, _) = pair(&mut session, frame, &frames[k - 1]);
            assert_eq!(bits(&flow), bits(&forward), "{precision:?} pair {k}");
            let packed: Vec<f32> = back
                .chunks(2 * (W + 3))
                .flat_map(|row| row[..2 * W].to_vec())
                .collect();
            assert_eq!(bits(&packed), bits(&backward), "{precision:?} pair {k}");
            for row in valid.chunks(W + 5) {
                assert!(row[..W].iter().all(|&v| v == 0 || v == csflow::VALID));
                assert!(row[W..].iter().all(|&v| v == 7), "wrote past the row");
            }
        }
    }
}

#[test]
fn size_changes_are_errors_and_reset_starts_a_new_stream() {
    let model = Model::bundled().unwrap();
    let frames = frames();
    let mut stream = Stream::new(
        &model,
        options(Precision::Int8, 1),
        StreamOptions::default(),
    )
    .unwrap();
    let mut flow = vec![0f32; 2 * W * H];
    let mut push = |stream: &mut Stream, data: &[u8], w: usize| {
        let frame = Image::new(data, w, H, 3 * W, PixelFormat::Rgb8).unwrap();
        stream.push(
            &frame,
            &mut StreamOutput::new(FlowOutput::dense(&mut flow, W)),
        )
    };
    assert!(push(&mut stream, &frames[0], W).unwrap().is_none());
    let err = push(&mut stream, &frames[1], W - 8).unwrap_err();
    assert!(
        matches!(&err, Error::InvalidArgument(m) if m.contains("152x128") && m.contains("160x128")),
        "{err}"
    );
    // The stream still holds frame 0.
    assert!(push(&mut stream, &frames[1], W).unwrap().is_some());
    stream.reset();
    assert!(!stream.has_previous());
    assert!(push(&mut stream, &frames[1], W - 8).unwrap().is_none());
    assert!(push(&mut stream, &frames[2], W - 8).unwrap().is_some());
    // Backward outputs need a bidirectional stream.
    let mut valid = vec![0u8; W * H];
    let mut out = StreamOutput {
        flow: FlowOutput::dense(&mut flow, W),
        backward: None,
        validity: Some(PlaneMut {
            data: &mut valid,
            stride: W,
        }),
    };
    stream.reset();
    stream.push(&image(&frames[0]), &mut out).unwrap();
    let err = stream.push(&image(&frames[1]), &mut out).unwrap_err();
    assert!(
        matches!(&err, Error::InvalidArgument(m) if m.contains("bidirectional")),
        "{err}"
    );
}

#[test]
fn budgets_limit_the_iterations_and_say_why() {
    let model = Model::bundled().unwrap();
    let frames = frames();
    let mut session = Session::new(&model, options(Precision::Int8, 6)).unwrap();
    let (a, b) = (image(&frames[0]), image(&frames[1]));
    let mut flow = vec![0f32; 2 * W * H];
    let mut run = |session: &mut Session, budget: Budget| {
        session.set_budget(budget).unwrap();
        let report = session
            .run_reported(&a, &b, &mut FlowOutput::dense(&mut flow, W))
            .unwrap();
        (report, flow.clone())
    };
    let (full, full_flow) = run(&mut session, Budget::default());
    assert_eq!((full.iterations, full.stop), (6, StopReason::Completed));

    let zero = Budget {
        deadline: Some(Duration::ZERO),
        ..Default::default()
    };
    let (report, one) = run(&mut session, zero);
    assert_eq!((report.iterations, report.stop), (1, StopReason::Deadline));

    let (report, three) = run(
        &mut session,
        Budget {
            max_iters: 3,
            ..Default::default()
        },
    );
    assert_eq!(
        (report.iterations, report.stop),
        (3, StopReason::MaxIterations)
    );
    // A capped run is the same computation as a session with fewer iterations.
    let mut short = Session::new(&model, options(Precision::Int8, 3)).unwrap();
    assert_eq!(
        bits(&pair(&mut short, &frames[0], &frames[1]).0),
        bits(&three)
    );
    let mut single = Session::new(&model, options(Precision::Int8, 1)).unwrap();
    assert_eq!(
        bits(&pair(&mut single, &frames[0], &frames[1]).0),
        bits(&one)
    );

    let (report, _) = run(
        &mut session,
        Budget {
            max_iters: 60,
            ..Default::default()
        },
    );
    assert_eq!((report.iterations, report.stop), (6, StopReason::Completed));

    let settled = Budget {
        converge_below: Some(1e9),
        ..Default::default()
    };
    let (report, _) = run(&mut session, settled);
    assert_eq!((report.iterations, report.stop), (1, StopReason::Converged));

    // A generous deadline changes nothing.
    let generous = Budget {
        deadline: Some(Duration::from_secs(3600)),
        ..Default::default()
    };
    let (report, flow) = run(&mut session, generous);
    assert_eq!((report.iterations, report.stop), (6, StopReason::Completed));
    assert_eq!(bits(&flow), bits(&full_flow));
    assert!(report.iteration_time > Duration::ZERO);

    // A deadline of a little more than one iteration stops before overrunning it.
    let per_iteration = full.iteration_time / 6;
    let tight = Budget {
        deadline: Some(per_iteration * 5 / 2),
        ..Default::default()
    };
    let (report, _) = run(&mut session, tight);
    assert!(
        report.iterations >= 1 && report.iterations < 6,
        "{report:?}"
    );
    assert_eq!(report.stop, StopReason::Deadline);

    let bad = Budget {
        converge_below: Some(f32::NAN),
        ..Default::default()
    };
    assert!(matches!(
        session.set_budget(bad),
        Err(Error::InvalidArgument(_))
    ));
}

#[test]
fn the_session_budget_limits_pushes() {
    let model = Model::bundled().unwrap();
    let frames = frames();
    let mut stream = Stream::new(
        &model,
        options(Precision::Int8, 4),
        StreamOptions::default(),
    )
    .unwrap();
    stream
        .session_mut()
        .set_budget(Budget {
            deadline: Some(Duration::ZERO),
            ..Default::default()
        })
        .unwrap();
    let mut flow = vec![0f32; 2 * W * H];
    for (k, frame) in frames.iter().enumerate().take(3) {
        let report = stream
            .push(
                &image(frame),
                &mut StreamOutput::new(FlowOutput::dense(&mut flow, W)),
            )
            .unwrap();
        if k > 0 {
            let r = report.unwrap().forward;
            assert_eq!((r.iterations, r.stop), (1, StopReason::Deadline));
        }
    }
}

#[test]
fn warm_start_starts_from_the_previous_flow() {
    let model = Model::bundled().unwrap();
    let frames = frames();
    let o = options(Precision::Int8, 2);
    let mut session = Session::new(&model, o).unwrap();
    for mode in [WarmStart::AddToInitial, WarmStart::ReplaceInitial] {
        let warm = StreamOptions {
            warm_start: mode,
            ..Default::default()
        };
        let mut stream = Stream::new(&model, o, warm).unwrap();
        let seq = [&frames[0], &frames[1], &frames[0]];
        for (k, frame) in seq.iter().enumerate() {
            let mut flow = vec![0f32; 2 * W * H];
            stream
                .push(
                    &image(frame),
                    &mut StreamOutput::new(FlowOutput::dense(&mut flow, W)),
                )
                .unwrap();
            if k == 0 {
                continue;
            }
            let (cold, _) = pair(&mut session, seq[k - 1], frame);
            assert!(flow.iter().all(|v| v.is_finite()));
            // The first pair has no previous flow: it is a cold pair; the second starts elsewhere.
            assert_eq!(bits(&flow) == bits(&cold), k == 1, "{mode:?} pair {k}");
        }
    }
}

//! Per-stage timing (`Session::set_stage_timing`): what each stage reports, and that timing changes
//! nothing in the flow.

mod common;
use common::*;
use csflow::{Precision, Session, SessionOptions, Stage};

#[test]
fn every_stage_is_timed_and_counted_and_the_flow_is_unchanged() {
    let fx = Fixture::load("bundled-kitti-1");
    for precision in [Precision::F32, Precision::Int8] {
        let options = SessionOptions {
            precision,
            iters: 3,
            ..fx.options()
        };
        let mut session = Session::new(&fx.model(), options).unwrap();
        let untimed = run(&mut session, &fx);
        assert!(
            session
                .stage_times()
                .iter()
                .all(|(_, t)| t.calls == 0 && t.macs == 0),
            "{precision:?}: stage figures without timing"
        );
        session.set_stage_timing(true);
        let timed = run(&mut session, &fx);
        assert_eq!(
            timed.flow, untimed.flow,
            "{precision:?}: timing changed the flow"
        );
        let times = session.stage_times();
        for (stage, t) in times.iter() {
            let calls = match stage {
                Stage::Lookup | Stage::Update => 3,
                _ => 1,
            };
            assert_eq!(t.calls, calls, "{precision:?} {stage:?} calls");
            assert!(t.seconds > 0.0, "{precision:?} {stage:?} has no time");
            // Pooling the pyramid is the one stage without multiply-accumulates.
            assert_eq!(
                t.macs == 0,
                stage == Stage::Pyramid,
                "{precision:?} {stage:?} MACs"
            );
        }
        let total = times.total_seconds();
        assert!(total > 0.0 && total.is_finite());
        // The update block's convolutions per iteration are fixed by the grid: the same MACs on
        // every iteration, a multiple of the 1/8 grid's cells.
        let cells = (fx.height.div_ceil(8) * fx.width.div_ceil(8)) as u64;
        assert_eq!(times.get(Stage::Update).macs % (3 * cells), 0);
        session.set_stage_timing(false);
        run(&mut session, &fx);
        assert!(session.stage_times().iter().all(|(_, t)| t.calls == 0));
    }
}

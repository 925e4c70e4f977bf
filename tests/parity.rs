//! Golden parity: the engine against the PyTorch reference (tools/reference), on fixtures it wrote.

mod common;
use common::*;
use csflow::Session;

const CASES: [&str; 4] = [
    "bundled-sintel-12",
    "bundled-kitti-1",
    "random-sintel-12",
    "random-kitti-1",
];

fn check(name: &str) {
    let fx = Fixture::load(name);
    let mut session = Session::new(&fx.model(), fx.options()).unwrap();
    let out = run(&mut session, &fx);
    let v0_scale = max_abs(&fx.v0).max(1e-3);
    let v0_err = max_abs_diff(&out.v0, &fx.v0);
    let low_err = max_abs_diff(&out.low, &fx.flow_low);
    let up_err = max_abs_diff(&out.flow, &fx.flow_up);
    let up_scale = max_abs(&fx.flow_up);
    eprintln!("{name} ({}): V0 max err {v0_err:.3e} (scale {v0_scale:.3e}), low {low_err:.3e}, full {up_err:.3e} (scale {up_scale:.3e})", session.isa());
    assert!(
        v0_err <= 1e-4 * v0_scale,
        "{name}: V0 differs by {v0_err} (relative {})",
        v0_err / v0_scale
    );
    let tolerance = if fx.meta["model"] == "random" {
        1e-5 * up_scale
    } else {
        1e-3
    };
    assert!(
        up_err <= tolerance,
        "{name}: full-resolution flow differs by {up_err} px (tolerance {tolerance})"
    );
    assert!(
        low_err * 8.0 <= tolerance,
        "{name}: low-resolution flow differs by {low_err} (tolerance {})",
        tolerance / 8.0
    );
}

#[test]
fn bundled_sintel_12_iterations() {
    check(CASES[0]);
}

#[test]
fn bundled_kitti_1_iteration() {
    check(CASES[1]);
}

#[test]
fn random_weights_sintel_12_iterations() {
    check(CASES[2]);
}

#[test]
fn random_weights_kitti_1_iteration() {
    check(CASES[3]);
}

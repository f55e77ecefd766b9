//! `sweep_pool::run`: the core's sweep on several threads gives the single-threaded result, cell
//! for cell, in the documented order, and reports every cell once.

use torqued::closed_loop::ClosedLoopConfig;
use torqued::control::{ControllerGains, ControllerKind};
use torqued::model::ArmModel;
use torqued::sim::SensorModel;
use torqued::sweep::{self, Axis, SweepConfig};
use torqued::sweep_pool;
use torqued::trajectory::Case;

#[test]
fn any_thread_count_gives_the_sequential_result_exactly() {
    let arm = ArmModel::paper_arm();
    let gains: Vec<ControllerGains> = ControllerKind::ALL
        .iter()
        .map(|k| ControllerGains::preset(*k, "paper-sim").unwrap())
        .collect();
    let mut case = Case::preset("paper-benchmark").unwrap();
    case.duration_s = 0.2;
    let cfg = SweepConfig::new(
        ClosedLoopConfig::new(case, SensorModel::by_name("hall").unwrap()),
        vec![
            Axis::parse("delay-periods=0:2:0.5").unwrap(),
            // 1e300 N·m: a diverged cell among the rest, in its place.
            Axis::parse("disturbance-nm=0,1e300").unwrap(),
        ],
    );
    let sequential = sweep::run(&arm, &gains, &cfg, &mut |_| {}).unwrap();
    assert!(sequential
        .cells
        .iter()
        .any(|c| c.outcome.status() == "diverged"));
    for threads in [1, 2, 3, 64] {
        let mut done = Vec::new();
        let pooled =
            sweep_pool::run(&arm, &gains, &cfg, threads, &mut |p| done.push(p.done)).unwrap();
        assert_eq!(pooled, sequential, "{threads} threads");
        assert_eq!(done, (1..=30).collect::<Vec<_>>(), "{threads} threads");
    }
    // A sweep that cannot run is refused by the pool as by the core.
    let mut bad = cfg.clone();
    bad.axes.clear();
    assert_eq!(
        sweep_pool::run(&arm, &gains, &bad, 2, &mut |_| {}).unwrap_err(),
        sweep::run(&arm, &gains, &bad, &mut |_| {}).unwrap_err()
    );
}

//! Robustness maps (issue 16 item 4): each cell is the plain closed-loop run of its point's
//! configuration, bit for bit; the grid's order is the documented one; a run that blows up is a
//! cell, not an abort; a sweep that cannot run is refused before anything runs.

use torqued_core::closed_loop::{self, ClosedLoopConfig};
use torqued_core::control::{Controller, ControllerConfig, ControllerGains, ControllerKind};
use torqued_core::figures::{self, Figures, FiguresConfig};
use torqued_core::model::{ArmModel, ModelScaling};
use torqued_core::sim::{Disturbance, SensorModel};
use torqued_core::sweep::{self, Axis, Outcome, Param, Progress, SweepConfig, SweepError};
use torqued_core::trajectory::Case;

/// Long enough for the controllers to act, short enough for a test.
const DURATION_S: f64 = 0.3;

fn base(sensor: &str) -> ClosedLoopConfig {
    let mut case = Case::preset("paper-benchmark").expect("built-in case");
    case.duration_s = DURATION_S;
    ClosedLoopConfig::new(case, SensorModel::by_name(sensor).expect("built-in sensor"))
}

fn gains(preset: &str) -> Vec<ControllerGains> {
    ControllerKind::ALL
        .iter()
        .map(|k| ControllerGains::preset(*k, preset).expect("preset"))
        .collect()
}

/// The plain run: what the sweep must give at a point, computed without it.
fn plain(model: &ArmModel, g: &ControllerGains, cfg: &ClosedLoopConfig) -> Figures {
    let ctl_cfg = ControllerConfig::new(g.clone(), cfg.plant.control_period_s);
    let (mut ctl, _) = Controller::new(model, ctl_cfg).unwrap();
    let rec = closed_loop::run(model, &mut ctl, cfg).unwrap();
    figures::compute(&rec, &FiguresConfig::paper(model.dof()))
}

fn figures_of(o: &Outcome) -> &Figures {
    o.figures()
        .unwrap_or_else(|| panic!("expected a run to the end, got {o:?}"))
}

#[test]
fn at_each_identity_value_a_cell_is_exactly_the_plain_run() {
    let arm = ArmModel::paper_arm();
    let g = gains("paper-sim");
    let base = base("hall");
    let expected: Vec<Figures> = g.iter().map(|g| plain(&arm, g, &base)).collect();
    // Each parameter at the value that changes nothing, beside one that does.
    for (spec, identity) in [
        ("delay-periods=0,1.5", 0),
        ("mismatch-pct=20,0", 1),
        ("hall-resolution-deg=0.1,0.3", 1),
        ("period-ms=2,1", 1),
        ("disturbance-nm=0,5", 0),
    ] {
        let cfg = SweepConfig::new(base.clone(), vec![Axis::parse(spec).unwrap()]);
        let r = sweep::run(&arm, &g, &cfg, &mut |_| {}).unwrap();
        for (c, plain_run) in expected.iter().enumerate() {
            let at = figures_of(&r.cell(&[identity], c).unwrap().outcome);
            assert_eq!(at, plain_run, "{spec}, {:?}", r.controllers[c]);
            let other = figures_of(&r.cell(&[1 - identity], c).unwrap().outcome);
            assert_ne!(other, plain_run, "{spec}: the other value changed nothing");
        }
    }
}

#[test]
fn drive_increments_change_the_twin_sensor_only_and_at_the_preset_value_nothing() {
    let arm = ArmModel::paper_arm_geared();
    let g = gains("paper-experiment");
    let base = base("drive");
    let cfg = SweepConfig::new(
        base.clone(),
        vec![Axis::parse("drive-increments=48,12").unwrap()],
    );
    let r = sweep::run(&arm, &g, &cfg, &mut |_| {}).unwrap();
    // The preset has 48 increments per motor turn on every joint.
    for (c, gains) in g.iter().enumerate() {
        let plain_run = plain(&arm, gains, &base);
        assert_eq!(figures_of(&r.cell(&[0], c).unwrap().outcome), &plain_run);
        assert_ne!(figures_of(&r.cell(&[1], c).unwrap().outcome), &plain_run);
    }
    // 12 increments by hand: the same model with the drivetrains changed.
    let joints = arm
        .joints()
        .iter()
        .cloned()
        .map(|mut j| {
            j.drivetrain
                .as_mut()
                .expect("the preset is geared")
                .increments_per_motor_turn = 12.0;
            j
        })
        .collect();
    let coarse = ArmModel::new(arm.name(), joints, arm.gravity_m_s2(), *arm.tool()).unwrap();
    assert_eq!(
        figures_of(&r.cell(&[1], 0).unwrap().outcome),
        &plain(&coarse, &g[0], &base)
    );
}

#[test]
fn a_two_dimensional_grid_is_point_major_first_axis_outermost_and_each_cell_is_its_point() {
    let arm = ArmModel::paper_arm();
    let g = gains("paper-sim");
    let base = base("ideal");
    let cfg = SweepConfig::new(
        base.clone(),
        vec![
            Axis::parse("delay-periods=0:1:0.5").unwrap(),
            Axis::parse("mismatch-pct=-10,10").unwrap(),
        ],
    );
    let mut seen = Vec::new();
    let r = sweep::run(&arm, &g, &cfg, &mut |p| seen.push(p)).unwrap();
    assert_eq!(r.cells.len(), 3 * 2 * 3);
    assert_eq!(
        r.controllers,
        [
            ControllerKind::DfontsmSta,
            ControllerKind::FontsmSta,
            ControllerKind::Fontsm
        ]
    );
    assert_eq!(seen.len(), 18);
    assert_eq!(
        seen.last(),
        Some(&Progress {
            done: 18,
            total: 18
        })
    );
    for (i, cell) in r.cells.iter().enumerate() {
        let (point, c) = (i / 3, i % 3);
        assert_eq!(cell.point, point);
        assert_eq!(cell.controller, r.controllers[c]);
        let expected = [[0.0, 0.5, 1.0][point / 2], [-10.0, 10.0][point % 2]];
        assert_eq!(cell.values, expected);
        assert_eq!(r.cell(&[point / 2, point % 2], c), Some(cell));
    }
    // One point checked against its configuration written by hand.
    let mut by_hand = base;
    by_hand.plant.control_delay_periods = 0.5;
    by_hand.mismatch = ModelScaling {
        mass: 1.1,
        inertia: 1.1,
        friction: 1.0,
    };
    for (c, gains) in g.iter().enumerate() {
        assert_eq!(
            figures_of(&r.cell(&[1, 1], c).unwrap().outcome),
            &plain(&arm, gains, &by_hand)
        );
    }
    assert_eq!(r.cell(&[3, 0], 0), None);
}

#[test]
fn a_run_that_blows_up_is_a_diverged_cell_and_the_rest_of_the_grid_runs() {
    let arm = ArmModel::paper_arm();
    let g = gains("paper-sim");
    let cfg = SweepConfig::new(
        base("ideal"),
        vec![Axis::parse("disturbance-nm=0,1e300,1").unwrap()],
    );
    let r = sweep::run(&arm, &g, &cfg, &mut |_| {}).unwrap();
    for c in 0..3 {
        assert_eq!(r.cell(&[0], c).unwrap().outcome.status(), "ran");
        match &r.cell(&[1], c).unwrap().outcome {
            Outcome::Diverged { t_s, reason } => {
                assert!(*t_s > 0.0 && *t_s <= DURATION_S, "{t_s}");
                assert!(
                    reason.contains("non-finite") || reason.contains("singular"),
                    "{reason}"
                );
            }
            o => panic!("expected a divergence, got {o:?}"),
        }
        assert_eq!(r.cell(&[2], c).unwrap().outcome.status(), "ran");
    }
}

#[test]
fn the_sine_disturbance_is_the_configured_one() {
    let arm = ArmModel::paper_arm();
    let g = &gains("paper-sim")[..1];
    let mut cfg = SweepConfig::new(
        base("ideal"),
        vec![Axis::parse("disturbance-nm=3").unwrap()],
    );
    cfg.disturbance_frequency_hz = 2.0;
    let r = sweep::run(&arm, g, &cfg, &mut |_| {}).unwrap();
    let mut by_hand = base("ideal");
    by_hand.disturbance = Disturbance::Sine {
        amplitude_nm: [3.0; 7],
        frequency_hz: 2.0,
    };
    assert_eq!(
        figures_of(&r.cells[0].outcome),
        &plain(&arm, &g[0], &by_hand)
    );
}

#[test]
fn gains_from_anywhere_run_in_the_order_given() {
    // A tuner hands over any gain sets: here two, in reverse order, one of them altered.
    let arm = ArmModel::paper_arm();
    let mut g = gains("paper-experiment");
    g.reverse();
    g.truncate(2);
    if let ControllerGains::Fontsm(j) = &mut g[0] {
        j[0].k1 *= 2.0;
    }
    let cfg = SweepConfig::new(base("ideal"), vec![Axis::parse("delay-periods=1").unwrap()]);
    let r = sweep::run(&arm, &g, &cfg, &mut |_| {}).unwrap();
    assert_eq!(
        r.controllers,
        [ControllerKind::Fontsm, ControllerKind::FontsmSta]
    );
    let mut by_hand = base("ideal");
    by_hand.plant.control_delay_periods = 1.0;
    assert_eq!(
        figures_of(&r.cells[0].outcome),
        &plain(&arm, &g[0], &by_hand)
    );
}

#[test]
fn a_sweep_that_cannot_run_is_refused_before_anything_runs() {
    let arm = ArmModel::paper_arm();
    let g = gains("paper-sim");
    let axis = |s: &str| Axis::parse(s).unwrap();
    let refused = |cfg: SweepConfig, g: &[ControllerGains]| {
        let mut ran = 0;
        let e = sweep::run(&arm, g, &cfg, &mut |_| ran += 1).unwrap_err();
        assert_eq!(ran, 0);
        e.to_string()
    };
    let c = |axes: Vec<Axis>| SweepConfig::new(base("ideal"), axes);
    assert_eq!(refused(c(vec![]), &g), "axes: one or two, got 0");
    assert_eq!(
        refused(
            c(vec![axis("delay-periods=0"), axis("delay-periods=1")]),
            &g
        ),
        "axes: delay-periods given twice"
    );
    assert_eq!(
        refused(c(vec![axis("hall-resolution-deg=0.1")]), &g),
        "hall-resolution-deg: needs the hall sensor, the sweep's sensor is ideal"
    );
    let hall = SweepConfig::new(base("hall"), vec![axis("drive-increments=48")]);
    assert_eq!(
        refused(hall, &g),
        "drive-increments: needs a drive sensor (drive, drive-rpm), the sweep's sensor is hall"
    );
    assert_eq!(
        refused(c(vec![axis("delay-periods=0")]), &[]),
        "gains: no controller to run"
    );
    let twice = vec![g[0].clone(), g[0].clone()];
    assert_eq!(
        refused(c(vec![axis("delay-periods=0")]), &twice),
        "gains: DFONTSM-STA given twice (one gain set per controller)"
    );
    let mut bad = g.clone();
    if let ControllerGains::FontsmSta(j) = &mut bad[1] {
        j[2].rho1 = -1.0;
    }
    let e = refused(c(vec![axis("delay-periods=0")]), &bad);
    assert!(e.starts_with("gains[1] (FONTSM-STA): joint[2].rho1"), "{e}");
    // The drive sensor needs drivetrains, which paper-arm has none of.
    let drive = SweepConfig::new(base("drive"), vec![axis("delay-periods=0")]);
    let e = refused(drive, &g);
    assert!(e.contains("needs a drivetrain on every joint"), "{e}");
    let mut f = c(vec![axis("disturbance-nm=1")]);
    f.disturbance_frequency_hz = 0.0;
    assert_eq!(
        refused(f, &g),
        "disturbance_frequency_hz: must be > 0, got 0"
    );
    // Axes built by hand are checked like parsed ones.
    assert!(matches!(
        Axis::new(Param::DelayPeriods, vec![0.0, -1.0]),
        Err(SweepError::Axis { .. })
    ));
}

//! Controller benchmarks: `cargo bench --bench control`.
//! Targets (issue 3): one DFONTSM-STA step (4 joints, with M, c, g) ≤ 1 µs; the per-step cost at
//! step 10⁶ within 10 % of step 10³; `torqued reproduce` (3 controllers × 10 s, hall sensors)
//! ≤ 1 s wall. Figures measured on this project's machine are in the README.

use std::hint::black_box;

use criterion::{criterion_group, criterion_main, Criterion};
use torqued::closed_loop::{self, ClosedLoopConfig};
use torqued::control::{
    ControlOutput, Controller, ControllerConfig, ControllerGains, ControllerKind,
};
use torqued::fractional::FractionalDerivative;
use torqued::model::ArmModel;
use torqued::reproduce::{self, ReproduceConfig};
use torqued::sim::SensorModel;
use torqued::trajectory::{Case, RefSample};

/// Inputs recorded from a closed-loop run (ideal sensors, DFONTSM-STA on `paper-benchmark`), so
/// the benchmarked steps see realistic, varying errors rather than one repeated state.
fn recorded_inputs() -> Vec<(RefSample, [f64; 4], [f64; 4])> {
    let arm = ArmModel::paper_arm();
    let gains = ControllerGains::preset(ControllerKind::DfontsmSta, "paper-sim").unwrap();
    let (mut ctl, _) = Controller::new(&arm, ControllerConfig::new(gains, 1e-3)).unwrap();
    let case = Case::preset("paper-benchmark").unwrap();
    let cfg = ClosedLoopConfig::new(case.clone(), SensorModel::Ideal);
    let rec = closed_loop::run(&arm, &mut ctl, &cfg).unwrap();
    let mut r = RefSample::default();
    (1..rec.t_s.len())
        .map(|k| {
            case.trajectory.sample(rec.t_s[k], &mut r);
            let q = [rec.q[k][0], rec.q[k][1], rec.q[k][2], rec.q[k][3]];
            // Velocity by central difference of the recorded positions (the recording has no q̇).
            let qd = [0, 1, 2, 3]
                .map(|i| (rec.q[(k + 1).min(rec.t_s.len() - 1)][i] - rec.q[k - 1][i]) / 2e-3);
            (r, q, qd)
        })
        .collect()
}

fn bench(c: &mut Criterion) {
    let inputs = recorded_inputs();
    let arm = ArmModel::paper_arm();
    for (name, warm) in [
        ("dfontsm_sta_step_at_1e3", 1_000usize),
        ("dfontsm_sta_step_at_1e6", 1_000_000),
    ] {
        let gains = ControllerGains::preset(ControllerKind::DfontsmSta, "paper-sim").unwrap();
        let (mut ctl, _) = Controller::new(&arm, ControllerConfig::new(gains, 1e-3)).unwrap();
        let mut out = ControlOutput::default();
        for k in 0..warm {
            let (r, q, qd) = &inputs[k % inputs.len()];
            ctl.step(r, q, qd, &mut out);
        }
        let mut k = 0;
        c.bench_function(name, |b| {
            b.iter(|| {
                let (r, q, qd) = &inputs[k % inputs.len()];
                k += 1;
                ctl.step(black_box(r), black_box(q), black_box(qd), &mut out)
            })
        });
    }
    for (name, steps) in [
        ("fractional_push_at_1e3", 1_000u64),
        ("fractional_push_at_1e6", 1_000_000),
    ] {
        let mut op = FractionalDerivative::new(0.9, 1e-3).unwrap();
        for k in 0..steps {
            op.push((k as f64 * 1e-3).sin());
        }
        let mut k = 0u64;
        c.bench_function(name, |b| {
            b.iter(|| {
                k += 1;
                op.push(black_box(((k % 1000) as f64 * 1e-3) - 0.5))
            })
        });
    }
    let mut op = FractionalDerivative::new(0.9, 1e-3).unwrap();
    for _ in 0..100_000 {
        op.push(0.0);
    }
    c.bench_function("fractional_push_zero_input", |b| {
        b.iter(|| op.push(black_box(0.0)))
    });
    let mut g = c.benchmark_group("reproduce");
    g.sample_size(10);
    let cfg = ReproduceConfig {
        case: Case::preset("paper-benchmark").unwrap(),
        gains: "paper-sim".into(),
        sensor: SensorModel::by_name("hall").unwrap(),
    };
    g.bench_function("three_controllers_10s_hall", |b| {
        b.iter(|| reproduce::run_all(&arm, &cfg).unwrap().len())
    });
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);

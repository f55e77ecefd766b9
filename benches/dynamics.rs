//! Dynamics and simulator benchmarks for `paper-arm`: `cargo bench --bench dynamics`.
//! Targets (issue 2): rnea ≤ 250 ns, forward dynamics ≤ 500 ns, one simulated second (hall
//! sensors) ≤ 25 ms. Figures measured on this project's 2-core machine are in the README.

use std::hint::black_box;

use criterion::{criterion_group, criterion_main, Criterion};
use torqued::dynamics::{self, Workspace};
use torqued::kinematics;
use torqued::model::ArmModel;
use torqued::sim::{Disturbance, Plant, PlantConfig, Sensor, SensorModel};
use torqued::trajectory::{Case, RefSample};

fn bench(c: &mut Criterion) {
    let arm = ArmModel::paper_arm();
    let mut ws = Workspace::new(&arm);
    let (q, qd, qdd) = (
        [0.1, 0.2, -0.3, 0.4],
        [1.0, -1.0, 0.5, 0.2],
        [0.3, 0.1, -0.2, 1.0],
    );
    let mut out = [0.0; 4];
    c.bench_function("rnea", |b| {
        b.iter(|| {
            dynamics::rnea(
                &arm,
                &mut ws,
                black_box(&q),
                black_box(&qd),
                black_box(&qdd),
                &mut out,
            )
        })
    });
    c.bench_function("crba", |b| {
        b.iter(|| dynamics::crba(&arm, &mut ws, black_box(&q)).get(0, 0))
    });
    c.bench_function("forward_dynamics", |b| {
        b.iter(|| {
            dynamics::forward_dynamics(
                &arm,
                &mut ws,
                black_box(&q),
                black_box(&qd),
                black_box(&qdd),
                &mut out,
            )
        })
    });
    c.bench_function("forward_kinematics", |b| {
        b.iter(|| kinematics::terminal_point(&arm, &mut ws, black_box(&q)))
    });
    // One simulated second: 1000 control periods of 10 RK4 sub-steps, hall sensors, and a
    // gravity-compensated PD law on the measurement (the controller's own cost is not counted
    // here: it is benchmarked with the controllers).
    let case = Case::preset("paper-benchmark").unwrap();
    // Plant::new checks integrator stability over 512 configurations: setup, not simulation.
    let fresh = Plant::new(arm.clone(), PlantConfig::default(), &[0.0; 4], &[0.0; 4]).unwrap();
    c.bench_function("simulate_1s_hall", |b| {
        b.iter(|| {
            let mut plant = fresh.clone();
            let mut sensor = Sensor::new(SensorModel::by_name("hall").unwrap(), 4, 1e-3, &[0.0; 4]);
            let (mut qm, mut qdm, mut g) = ([0.0; 7], [0.0; 7], [0.0; 4]);
            let mut r = RefSample::default();
            let mut tau = [0.0; 4];
            for k in 0..1000 {
                sensor.measure(plant.q(), plant.qd(), &mut qm, &mut qdm);
                case.trajectory.sample(k as f64 * 1e-3, &mut r);
                dynamics::gravity(&arm, &mut ws, &qm[..4], &mut g);
                for i in 0..4 {
                    tau[i] = g[i] + 50.0 * (r.q[i] - qm[i]) + 5.0 * (r.qd[i] - qdm[i]);
                }
                plant.step(&tau, &Disturbance::None).unwrap();
            }
            plant.q()[0]
        })
    });
}

criterion_group!(benches, bench);
criterion_main!(benches);

//! Instructions per controller step after a warm-up, for a deterministic check that the per-step
//! cost does not grow with the session's length (wall-clock benchmarks on a shared VM are noisy):
//!
//! ```sh
//! cargo build --release --example step_cost
//! for w in 1000 1000000; do
//!   valgrind --tool=callgrind --collect-atstart=no --toggle-collect='*measured*' \
//!     --callgrind-out-file=/tmp/cg.$w target/release/examples/step_cost $w 10000
//! done   # then: total Ir / 10000 = instructions per DFONTSM-STA step
//! ```
//!
//! The inputs cycle through a deterministic, varying trajectory so that no joint sits at e = 0.

use std::hint::black_box;

use torqued::control::{
    ControlOutput, Controller, ControllerConfig, ControllerGains, ControllerKind,
};
use torqued::model::ArmModel;
use torqued::trajectory::{Case, RefSample};

fn input(case: &Case, k: usize, r: &mut RefSample) -> [f64; 4] {
    case.trajectory.sample((k % 10_000) as f64 * 1e-3, r);
    let wobble = 0.01 * ((k % 977) as f64 * 0.05).sin();
    [
        r.q[0] - wobble,
        r.q[1] + wobble,
        r.q[2] - 0.5 * wobble,
        r.q[3] + 0.3 * wobble,
    ]
}

#[inline(never)]
fn measured(ctl: &mut Controller, case: &Case, from: usize, steps: usize) -> f64 {
    let (mut r, mut out) = (RefSample::default(), ControlOutput::default());
    for k in from..from + steps {
        let q = input(case, k, &mut r);
        ctl.step(
            black_box(&r),
            black_box(&q),
            black_box(&r.qd[..4]),
            &mut out,
        );
    }
    out.tau_nm[0]
}

fn main() {
    let mut args = std::env::args().skip(1).map(|a| a.parse::<usize>());
    let (Some(Ok(warm)), Some(Ok(steps))) = (args.next(), args.next()) else {
        eprintln!("usage: step_cost WARMUP_STEPS MEASURED_STEPS");
        std::process::exit(2);
    };
    let arm = ArmModel::paper_arm();
    let gains = ControllerGains::preset(ControllerKind::DfontsmSta, "paper-sim").expect("preset");
    let (mut ctl, _) =
        Controller::new(&arm, ControllerConfig::new(gains, 1e-3)).expect("controller");
    let case = Case::preset("paper-benchmark").expect("case");
    let (mut r, mut out) = (RefSample::default(), ControlOutput::default());
    for k in 0..warm {
        let q = input(&case, k, &mut r);
        ctl.step(&r, &q, &r.qd[..4], &mut out);
    }
    let t = std::time::Instant::now();
    let last = measured(&mut ctl, &case, warm, steps);
    let ns = t.elapsed().as_nanos() as f64 / steps as f64;
    println!("warm-up {warm} steps, then {steps} steps: {ns:.0} ns/step (incl. reference sampling), τ0 = {last:.4}");
}

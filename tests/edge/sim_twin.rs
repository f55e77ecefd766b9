//! The `sim` transport end to end: the edge agent's cycle on simulated EPOS4 drives (bring-up,
//! PDOs, CiA 402, units, the supervisor), its gRPC link to a real in-process `torqued serve`,
//! and the server's DFONTSM-STA session, tracking `paper-benchmark`. The same controller in
//! `closed_loop` (what `torqued reproduce` runs) is the yardstick: the twin must track as well,
//! up to what the transport adds (encoder and rpm quantisation, ‰ torque steps, the few cycles
//! of enabling).
//!
//! Lockstep: each cycle waits for the server's answer, so the result does not depend on how
//! loaded this machine is.

use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

use torqued::closed_loop::{self, ClosedLoopConfig};
use torqued::control::{Controller, ControllerConfig, ControllerGains, ControllerKind};
use torqued::edge::bring_up::bring_up;
use torqued::edge::bus::sim::{SimBus, SimClock};
use torqued::edge::config::EdgeConfig;
use torqued::edge::cycle::Cycle;
use torqued::edge::cycle_config::CycleConfig;
use torqued::edge::{link, Phase, Shared};
use torqued::model::ArmModel;
use torqued::sim::SensorModel;
use torqued::trajectory::{Case, RefSample};

const PERIOD_S: f64 = 0.002;

fn config(url: &str) -> EdgeConfig {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/examples/edge-sim.toml");
    let mut text = std::fs::read_to_string(path).unwrap();
    for (from, to) in [
        (
            "url = \"http://127.0.0.1:50051\"",
            format!("url = \"{url}\""),
        ),
        (
            "gains = \"paper-experiment\"",
            "gains = \"paper-sim\"".to_string(),
        ),
        (
            "trajectory = \"hold\"",
            "trajectory = \"paper-benchmark\"".to_string(),
        ),
        // As closed_loop and `torqued reproduce` start: the reference as given, e(0) and ė(0)
        // from the trajectory (the agent's own default starts from the arm's state).
        ("start = \"from-state\"", "start = \"as-given\"".to_string()),
        ("lockstep = false", "lockstep = true".to_string()),
        // A fine encoder (4 × 16384 lines) instead of hall sensors.
        (
            "increments_per_motor_turn = 48.0",
            "increments_per_motor_turn = 65536.0".to_string(),
        ),
        // closed_loop has no rate limit: leave room for the controller's own switching.
        (
            "torque_rate_nm_s = 3000.0",
            "torque_rate_nm_s = 1000000.0".to_string(),
        ),
        (
            "torque_rate_nm_s = 1000.0",
            "torque_rate_nm_s = 1000000.0".to_string(),
        ),
        // The controller's first transient drives joint 2 to 5.4 rad/s in closed_loop too:
        // above the example's 4 rad/s, which would (rightly) stop a real arm.
        (
            "velocity_limit_rad_s = 4.0",
            "velocity_limit_rad_s = 10.0".to_string(),
        ),
    ] {
        assert!(text.contains(from), "{from}");
        text = text.replace(from, &to);
    }
    EdgeConfig::parse(&text, "edge-sim (test)").unwrap()
}

struct Tracking {
    rmse_rad: [f64; 4],
    tau_rms_nm: [f64; 4],
}

fn rmse(errors: &[[f64; 4]], from: usize) -> [f64; 4] {
    let n = (errors.len() - from) as f64;
    std::array::from_fn(|j| (errors[from..].iter().map(|e| e[j] * e[j]).sum::<f64>() / n).sqrt())
}

fn closed_loop_reference(case: &Case, limits: &[f64]) -> (Tracking, Vec<[f64; 4]>) {
    let model = ArmModel::paper_arm();
    let mut loop_cfg = ClosedLoopConfig::new(case.clone(), SensorModel::Ideal);
    loop_cfg.plant.control_period_s = PERIOD_S;
    let gains = ControllerGains::preset(ControllerKind::DfontsmSta, "paper-sim").unwrap();
    let mut ctl_cfg = ControllerConfig::new(gains, PERIOD_S);
    ctl_cfg.torque_limits_nm = Some(limits.to_vec());
    let (mut ctl, _) = Controller::new(&model, ctl_cfg).unwrap();
    let rec = closed_loop::run(&model, &mut ctl, &loop_cfg).unwrap();

    let errors: Vec<[f64; 4]> = rec
        .q
        .iter()
        .zip(&rec.q_d)
        .map(|(q, qd)| std::array::from_fn(|j| q[j] - qd[j]))
        .collect();
    let taus: Vec<[f64; 4]> = rec
        .tau_nm
        .iter()
        .map(|t| std::array::from_fn(|j| t[j]))
        .collect();
    let from = (1.0 / PERIOD_S) as usize;
    (
        Tracking {
            rmse_rad: rmse(&errors, from),
            tau_rms_nm: rmse(&taus, from),
        },
        taus,
    )
}

#[test]
fn the_sim_twin_tracks_the_benchmark_as_well_as_the_closed_loop() {
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .unwrap();
    let addr = rt.block_on(async {
        let (listener, addr) = torqued::server::bind("127.0.0.1:0".parse().unwrap())
            .await
            .unwrap();
        tokio::spawn(torqued::server::serve_on(
            listener,
            Default::default(),
            std::future::pending(),
        ));
        addr
    });
    let cfg = config(&format!("http://{addr}"));
    let cycle_cfg = CycleConfig::from_edge(&cfg);
    assert_eq!(cycle_cfg.period, Duration::from_secs_f64(PERIOD_S));
    let bus = SimBus::for_joints(
        ArmModel::paper_arm(),
        &cfg.joints,
        &[0.0; 4],
        cycle_cfg.period,
        SimClock::Virtual,
    )
    .unwrap();
    let up = bring_up(bus, cycle_cfg, &mut |_, _| {}).unwrap();
    let shared = Shared::new();
    let mut cycle = Cycle::new(up, shared.clone()).unwrap();
    let client = torqued::edge::client_config(&cfg).unwrap();
    rt.spawn(link::run(
        link::LinkConfig::from_edge(&cfg, client),
        shared.clone(),
        None,
    ));
    let started = Instant::now();
    while !shared.link_up.load(Ordering::Acquire) {
        assert!(started.elapsed() < Duration::from_secs(60), "no link");
        std::thread::sleep(Duration::from_millis(5));
    }

    // Lockstep: a cycle, then wait for the torque answering its sample (as Cycle::run does).
    let case = Case::preset("paper-benchmark").unwrap();
    let steps = (case.duration_s / PERIOD_S).round() as u64 + 1;
    let mut errors = Vec::with_capacity(steps as usize);
    let mut taus = Vec::with_capacity(steps as usize);
    let mut r = RefSample::default();
    shared.request_arm();
    let mut enabling_cycles = 0;
    for k in 0..steps {
        let t = k as f64 * PERIOD_S;
        cycle.step(t);
        if cycle.phase() != Phase::Running {
            assert!(
                matches!(cycle.phase(), Phase::Enabling | Phase::Disarmed),
                "cycle {k}: {:?}",
                cycle.phase()
            );
            enabling_cycles += 1;
        }
        let q = cycle.bus_mut().plant().q().to_vec();
        case.trajectory.sample(t, &mut r);
        errors.push(std::array::from_fn(|j| q[j] - r.q[j]));
        let rep = shared.report().unwrap();
        taus.push(std::array::from_fn(|j| rep.applied_nm[j]));
        let until = Instant::now() + Duration::from_secs(30);
        while shared.latest_command().map(|(_, c)| c.seq) != Some(k) {
            assert!(Instant::now() < until, "no answer to sample {k}");
            std::thread::yield_now();
        }
    }
    assert!(enabling_cycles <= 5, "{enabling_cycles} cycles to enable");
    assert_eq!(cycle.phase(), Phase::Running, "the run never stopped");
    assert_eq!(shared.stats.misses.load(Ordering::Relaxed), 0);
    // Lockstep: every sample woke the link once, went out once and came back once.
    assert_eq!(shared.stats.link_wake.count(), steps);
    assert_eq!(shared.stats.round_trip.count(), steps);
    assert!(shared.stats.round_trip.max() > Duration::ZERO);
    assert_eq!(shared.stats.longest_miss_streak.load(Ordering::Relaxed), 0);

    let limits: Vec<f64> = cfg.envelope.torque_limit_nm[..4].to_vec();
    let (reference, _) = closed_loop_reference(&case, &limits);
    let from = (1.0 / PERIOD_S) as usize;
    let twin = Tracking {
        rmse_rad: rmse(&errors, from),
        tau_rms_nm: rmse(&taus, from),
    };
    for j in 0..4 {
        eprintln!(
            "joint {j}: RMSE after 1 s twin {:.3e} rad, closed loop {:.3e} rad; torque RMS twin {:.3} N·m, closed loop {:.3} N·m",
            twin.rmse_rad[j], reference.rmse_rad[j], twin.tau_rms_nm[j], reference.tau_rms_nm[j]
        );
        // As well as the closed loop: within 25 % of its error (or 0.1 mrad, the quantisation
        // floor), with a torque of the same size.
        assert!(
            twin.rmse_rad[j] <= 1.25 * reference.rmse_rad[j] + 1e-4,
            "joint {j}: twin {:e} vs closed loop {:e}",
            twin.rmse_rad[j],
            reference.rmse_rad[j]
        );
        let ratio = twin.tau_rms_nm[j] / reference.tau_rms_nm[j];
        assert!(
            (0.8..1.25).contains(&ratio),
            "joint {j}: torque RMS ratio {ratio}"
        );
    }
}

//! Experiments on a real arm's edge agent, against an in-process server on 127.0.0.1 with a
//! temporary SQLite store: the edge agent on the `sim` transport (simulated EPOS4s, lockstep)
//! runs a comparison end to end; runs wait for an armed agent and take the arm one at a time; and,
//! with a scripted agent speaking `AgentService` directly, the server's side of the protocol:
//! a Hello that is checked, one agent per arm, samples that are checked, and a run whose agent
//! disconnects fails for good.

use std::path::{Path, PathBuf};
use std::time::Duration;

use tokio::sync::mpsc;
use tonic::Code;
use torqued::client::{self, ClientConfig, ExperimentClient};
use torqued::edge::config::EdgeConfig;
use torqued::experiment::plan::paper_comparison;
use torqued::server::experiments::{ExperimentOptions, Storage};
use torqued::server::{self, ServeOptions};
use torqued::wire::proto::v1 as pb;

use crate::common;
use common::experiments::{get, state, submit};

pub(crate) const ARM: &str = "sim-arm";

pub(crate) fn data_dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("torqued-arm-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

pub(crate) async fn serve(dir: &Path) -> String {
    let (listener, addr) = server::bind("127.0.0.1:0".parse().unwrap()).await.unwrap();
    serve_with_store(listener.into(), dir, Default::default());
    format!("http://{addr}")
}

/// The same server on a Unix socket in `dir` (where an agent's stream is framed); its
/// `unix:PATH` url and its metrics.
pub(crate) async fn serve_unix(
    dir: &Path,
) -> (String, std::sync::Arc<torqued::telemetry::Metrics>) {
    std::fs::create_dir_all(dir).unwrap();
    let listen: torqued::server::listener::ListenAddr =
        format!("unix:{}", dir.join("torqued.sock").display())
            .parse()
            .unwrap();
    let (listener, url) = listen.bind().await.unwrap();
    let metrics = std::sync::Arc::new(torqued::telemetry::Metrics::default());
    serve_with_store(listener, dir, metrics.clone());
    (url, metrics)
}

fn serve_with_store(
    listener: torqued::server::listener::Listener,
    dir: &Path,
    metrics: std::sync::Arc<torqued::telemetry::Metrics>,
) {
    let options = ServeOptions {
        metrics,
        experiments: Some(ExperimentOptions {
            storage: Storage::Sqlite {
                data_dir: dir.to_path_buf(),
            },
            workers: 1,
            admins: vec![],
            arm_run_margin: torqued::experiment::arm_worker::DEFAULT_RUN_MARGIN,
            arms: torqued::server::arms::ArmAccess::open(),
            limits: Default::default(),
        }),
        ..Default::default()
    };
    tokio::spawn(server::serve_on(listener, options, std::future::pending()));
}

/// The example sim agent, in lockstep (deterministic, faster than real time), on `url`;
/// `like_closed_loop`: with a fine encoder and no torque rate limit, as the server's simulator
/// has (tests/edge_sim.rs does the same for its comparison).
pub(crate) fn agent_config(url: &str, arm_on_start: bool, like_closed_loop: bool) -> EdgeConfig {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/examples/edge-sim.toml");
    let mut text = std::fs::read_to_string(path).unwrap();
    let mut edits = vec![
        (
            "url = \"http://127.0.0.1:50051\"",
            format!("url = \"{url}\""),
        ),
        ("lockstep = false", "lockstep = true".into()),
        (
            "arm_on_start = false",
            format!("arm_on_start = {arm_on_start}"),
        ),
        (
            "control_listen = \"127.0.0.1:9310\"",
            "control_listen = \"127.0.0.1:0\"".into(),
        ),
    ];
    if like_closed_loop {
        edits.extend([
            (
                "increments_per_motor_turn = 48.0",
                "increments_per_motor_turn = 65536.0".into(),
            ),
            (
                "torque_rate_nm_s = 3000.0",
                "torque_rate_nm_s = 1000000.0".into(),
            ),
            (
                "torque_rate_nm_s = 1000.0",
                "torque_rate_nm_s = 1000000.0".into(),
            ),
            // FONTSM's transient passes 4 rad/s on joint 2 in the simulator too: the example's
            // limit would (rightly) stop a real arm, as a test below checks.
            (
                "velocity_limit_rad_s = 4.0",
                "velocity_limit_rad_s = 10.0".into(),
            ),
        ]);
    }
    for (from, to) in edits {
        assert!(text.contains(from), "{from}");
        text = text.replace(from, &to);
    }
    EdgeConfig::parse(&text, "edge-sim (test)").unwrap()
}

/// Starts the agent; its control endpoint's address, and a switch that stops it.
pub(crate) async fn start_agent(
    cfg: EdgeConfig,
) -> (std::net::SocketAddr, tokio::sync::oneshot::Sender<()>) {
    let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
    let (ready_tx, ready_rx) = tokio::sync::oneshot::channel();
    tokio::spawn(async move {
        let r = torqued::edge::run(
            cfg,
            async {
                let _ = stopped.await;
            },
            move |addr| {
                let _ = ready_tx.send(addr);
            },
        )
        .await;
        r.unwrap();
    });
    let addr = tokio::time::timeout(Duration::from_secs(60), ready_rx)
        .await
        .expect("the agent brings its drives up")
        .unwrap();
    (addr, stop)
}

/// POST to the agent's operator endpoint (blocking; tiny), with the operator token the agent
/// wrote for its port (as `torqued edge arm` reads it): the status line and the body.
pub(crate) fn operator(addr: std::net::SocketAddr, path: &str) -> String {
    use torqued::edge::operator_auth::{default_token_path, OperatorToken};
    let token = OperatorToken::read(&default_token_path(addr.port())).unwrap();
    let (status, body) =
        torqued::edge::operator::request(&addr.to_string(), "POST", path, Some(token.as_str()))
            .unwrap();
    format!("{status}\r\n\r\n{body}")
}

pub(crate) async fn experiments(url: &str) -> ExperimentClient {
    client::experiments(&ClientConfig::plaintext(url.to_string()))
        .await
        .unwrap()
}

/// Polls until `done` (bounded: a slow machine gets minutes, a hang fails).
pub(crate) async fn wait_until(
    c: &mut ExperimentClient,
    id: &str,
    what: &str,
    done: impl Fn(&pb::Experiment) -> bool,
) -> pb::Experiment {
    let start = std::time::Instant::now();
    loop {
        let e = get(c, id).await;
        if done(&e) {
            return e;
        }
        assert!(start.elapsed() < Duration::from_secs(240), "{what}: {e:?}");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

pub(crate) fn finished(e: &pb::Experiment) -> bool {
    !matches!(
        state(e),
        pb::ExperimentState::Queued | pb::ExperimentState::Running
    )
}

/// The paper's comparison for the arm: no simulator settings, the agent's period.
pub(crate) fn arm_spec(duration_s: f64) -> pb::ExperimentSpec {
    let mut s = paper_comparison("paper-experiment", duration_s);
    s.target = ARM.into();
    s.sim = None;
    s
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_comparison_runs_through_the_edge_agent_on_simulated_drives() {
    let dir = data_dir("e2e");
    let url = serve(&dir).await;
    let (_agent, _stop) = start_agent(agent_config(&url, true, true)).await;
    let mut c = experiments(&url).await;
    let duration_s = 2.0;
    let e = submit(&mut c, arm_spec(duration_s)).await;
    let done = wait_until(&mut c, &e.id, "the arm's experiment ends", finished).await;
    assert_eq!(state(&done), pb::ExperimentState::Succeeded, "{done:?}");
    assert_eq!((done.runs_done, done.attempts), (3, 1));

    // The same comparison in the server's own simulator, at the agent's 2 ms and ideal sensors.
    // The agent's simulated drives are another implementation of the plant, behind CANopen:
    // velocities in whole motor rpm, torques in ‰ of the rated torque, and the torque of a
    // sample applied at the next SYNC. DFONTSM-STA (the paper's controller) must agree closely;
    // the two baselines switch harder and feel those differences more (measured: FONTSM-STA
    // 142 vs 108 mm, FONTSM 54 vs 28 mm), so they are only held to the same order.
    let mut sim = paper_comparison("paper-experiment", duration_s);
    sim.control_period_s = 0.002;
    sim.sim = None;
    let s = submit(&mut c, sim).await;
    let sim_done = wait_until(&mut c, &s.id, "the simulated one ends", finished).await;
    assert_eq!(state(&sim_done), pb::ExperimentState::Succeeded);
    let results = |id: String| {
        let mut c = c.clone();
        async move {
            c.results(pb::ResultsRequest { experiment_id: id })
                .await
                .unwrap()
                .into_inner()
        }
    };
    let (arm, simulated) = (results(e.id.clone()).await, results(s.id.clone()).await);
    assert_eq!(arm.runs.len(), 3);
    for (a, s) in arm.runs.iter().zip(&simulated.runs) {
        let (ma, ms) = (a.metrics.as_ref().unwrap(), s.metrics.as_ref().unwrap());
        let (ta, ts) = (ma.terminal_rmse_mm[3], ms.terminal_rmse_mm[3]);
        println!(
            "run {} kind {}: terminal distance RMSE arm {ta:.2} mm, sim {ts:.2} mm",
            a.index, a.kind
        );
        assert!(ta.is_finite() && ta > 0.0);
        let band = if a.kind == pb::ControllerKind::DfontsmSta as i32 {
            0.9..1.1
        } else {
            0.5..3.0
        };
        assert!(
            band.contains(&(ta / ts)),
            "run {}: arm {ta} mm vs simulated {ts} mm",
            a.index
        );
    }

    // Each run's series: one sample per 2 ms cycle of the run, from t = 0.
    let mut series = c
        .series(pb::SeriesRequest {
            experiment_id: e.id.clone(),
            run_index: 0,
        })
        .await
        .unwrap()
        .into_inner();
    let mut csv = Vec::new();
    while let Some(chunk) = series.message().await.unwrap() {
        csv.extend_from_slice(&chunk.data);
    }
    let csv = String::from_utf8(csv).unwrap();
    let rows: Vec<&str> = csv.lines().skip(1).collect();
    assert_eq!(
        rows.len(),
        (duration_s / 0.002) as usize + 1,
        "{}",
        &csv[..200]
    );
    assert!(
        rows[0].starts_with("0,") || rows[0].starts_with("0.0"),
        "{}",
        rows[0]
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

/// The same arm experiment through an agent whose streams are framed (the server on a Unix
/// socket: the link's own session and every run's stream handed over) and through one on gRPC:
/// the same runs, the same series' shape, and results that agree as closely as two gRPC agents
/// agree with each other — not to the bit even in lockstep, since a run starts at the cycle
/// where its handover lands (measured over three runs, framed against gRPC: DFONTSM-STA within
/// 0.015 %, the hard-switching baselines within 1 %; two gRPC agents differ as much). Held to
/// 0.1 % for DFONTSM-STA, 5 % for the baselines.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_arm_experiment_over_framed_streams_agrees_with_one_over_grpc() {
    let mut outcomes = Vec::new();
    for framed in [false, true] {
        let dir = data_dir(if framed { "framed" } else { "grpc" });
        let (url, metrics) = if framed {
            let (url, m) = serve_unix(&dir).await;
            (url, Some(m))
        } else {
            (serve(&dir).await, None)
        };
        let cfg = agent_config(&url, true, true);
        let want = if framed {
            torqued::edge::config::ServerStream::Framed
        } else {
            torqued::edge::config::ServerStream::Grpc
        };
        assert_eq!(cfg.server_stream, want);
        let (_agent, stop) = start_agent(cfg).await;
        let mut c = experiments(&url).await;
        let e = submit(&mut c, arm_spec(0.5)).await;
        let done = wait_until(&mut c, &e.id, "the arm's experiment ends", finished).await;
        assert_eq!(state(&done), pb::ExperimentState::Succeeded, "{done:?}");
        let results = c
            .results(pb::ResultsRequest {
                experiment_id: e.id.clone(),
            })
            .await
            .unwrap()
            .into_inner();
        let mut series = Vec::new();
        for run in 0..results.runs.len() as u32 {
            let mut s = c
                .series(pb::SeriesRequest {
                    experiment_id: e.id.clone(),
                    run_index: run,
                })
                .await
                .unwrap()
                .into_inner();
            let mut csv = Vec::new();
            while let Some(chunk) = s.message().await.unwrap() {
                csv.extend_from_slice(&chunk.data);
            }
            series.push(csv);
        }
        let _ = stop.send(());
        if let Some(m) = metrics {
            // More framed attaches than runs: the link's own session alone would be one (the
            // runs' handed-over streams would be gRPC's otherwise).
            let framed_streams = m.framed_streams.load(std::sync::atomic::Ordering::Relaxed);
            assert!(
                framed_streams > results.runs.len() as u64,
                "{framed_streams} framed streams"
            );
        }
        outcomes.push((results.runs, series));
        let _ = std::fs::remove_dir_all(&dir);
    }
    let (grpc, framed) = (&outcomes[0], &outcomes[1]);
    assert_eq!(grpc.0.len(), 3);
    assert_eq!(framed.0.len(), 3);
    for (g, f) in grpc.0.iter().zip(&framed.0) {
        assert_eq!((g.index, g.kind), (f.index, f.kind));
        let (gm, fm) = (g.metrics.as_ref().unwrap(), f.metrics.as_ref().unwrap());
        let within = if g.kind == pb::ControllerKind::DfontsmSta as i32 {
            1e-3
        } else {
            5e-2
        };
        for (a, b) in gm.terminal_rmse_mm.iter().zip(&fm.terminal_rmse_mm) {
            println!(
                "run {} kind {}: terminal RMSE gRPC {a:.4} mm, framed {b:.4} mm ({:+.4} %)",
                g.index,
                g.kind,
                100.0 * (b - a) / a
            );
            assert!(a.is_finite() && *a > 0.0);
            assert!(
                ((a - b) / a).abs() < within,
                "run {}: terminal RMSE {a} mm over gRPC, {b} mm framed",
                g.index
            );
        }
    }
    for (g, f) in grpc.1.iter().zip(&framed.1) {
        let (g, f) = (String::from_utf8_lossy(g), String::from_utf8_lossy(f));
        assert_eq!(g.lines().next(), f.lines().next(), "the series' columns");
        assert_eq!(g.lines().count(), f.lines().count(), "a sample per cycle");
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn runs_wait_for_an_armed_agent_and_take_the_arm_one_at_a_time() {
    let dir = data_dir("lease");
    let url = serve(&dir).await;
    let (agent, _stop) = start_agent(agent_config(&url, false, false)).await;
    let mut c = experiments(&url).await;
    let one = |name: &str| {
        let mut s = arm_spec(0.5);
        s.name = name.into();
        s.controllers.truncate(1);
        s
    };
    let a = submit(&mut c, one("first")).await;
    let b = submit(&mut c, one("second")).await;
    // Disarmed: the agent is connected, but nothing starts by itself.
    tokio::time::sleep(Duration::from_millis(1500)).await;
    for id in [&a.id, &b.id] {
        assert_eq!(state(&get(&mut c, id).await), pb::ExperimentState::Queued);
    }
    let answer = tokio::task::spawn_blocking(move || operator(agent, "/arm"))
        .await
        .unwrap();
    assert!(answer.starts_with("HTTP/1.1 200"), "{answer}");
    let a = wait_until(&mut c, &a.id, "first", finished).await;
    let b = wait_until(&mut c, &b.id, "second", finished).await;
    assert_eq!(state(&a), pb::ExperimentState::Succeeded, "{a:?}");
    assert_eq!(state(&b), pb::ExperimentState::Succeeded, "{b:?}");
    // One at a time: the second started after the first had finished.
    assert!(b.started_unix_ms >= a.finished_unix_ms, "{a:?} {b:?}");
    std::fs::remove_dir_all(&dir).unwrap();
}

/// A scripted agent: its messages in, the server's instructions out.
pub(crate) struct FakeAgent {
    pub(crate) tx: mpsc::Sender<pb::AgentMessage>,
    pub(crate) rx: tonic::Streaming<pb::AgentInstruction>,
}

pub(crate) fn msg(m: pb::agent_message::Msg) -> pb::AgentMessage {
    pb::AgentMessage { msg: Some(m) }
}

/// A heartbeat of a 4-joint arm at rest: ready, or busy with a run (then not ready).
pub(crate) fn beat(busy: bool) -> pb::agent_message::Msg {
    pb::agent_message::Msg::Heartbeat(pb::AgentHeartbeat {
        ready: !busy,
        phase: "running".into(),
        busy,
        q_rad: vec![0.0; 4],
    })
}

pub(crate) fn ready_beat() -> pb::agent_message::Msg {
    beat(false)
}

/// The agent's end of a run it was sent.
pub(crate) fn run_finished(
    a: &pb::RunAssignment,
    ok: bool,
    reason: &str,
    samples: u64,
) -> pb::agent_message::Msg {
    pb::agent_message::Msg::Finished(pb::RunFinished {
        experiment_id: a.experiment_id.clone(),
        run_index: a.run_index,
        ok,
        reason: reason.into(),
        samples,
    })
}

pub(crate) fn hello(arm: &str) -> pb::AgentHello {
    pb::AgentHello {
        arm: arm.into(),
        dof: 4,
        control_period_s: 0.002,
        speed_limit_rad_s: 0.5,
        rest_q_rad: vec![0.0; 4],
        settle_s: 0.5,
        run_margin_s: 5.0,
    }
}

pub(crate) async fn fake_agent(
    url: &str,
    hello: pb::AgentHello,
) -> Result<FakeAgent, tonic::Status> {
    fake_agent_as(&ClientConfig::plaintext(url.to_string()), hello).await
}

/// A scripted agent connecting as `cfg` says (with a token, say).
pub(crate) async fn fake_agent_as(
    cfg: &ClientConfig,
    hello: pb::AgentHello,
) -> Result<FakeAgent, tonic::Status> {
    let mut agents = client::agents(cfg).await.unwrap();
    let (tx, rx) = mpsc::channel(64);
    tx.send(msg(pb::agent_message::Msg::Hello(hello)))
        .await
        .unwrap();
    let rx = agents
        .register(tokio_stream::wrappers::ReceiverStream::new(rx))
        .await?
        .into_inner();
    Ok(FakeAgent { tx, rx })
}

impl FakeAgent {
    pub(crate) async fn send(&self, m: pb::agent_message::Msg) {
        self.tx.send(msg(m)).await.unwrap();
    }

    pub(crate) async fn ready(&self) {
        self.send(ready_beat()).await;
    }

    pub(crate) async fn assignment(&mut self) -> pb::RunAssignment {
        let i = tokio::time::timeout(Duration::from_secs(60), self.rx.message())
            .await
            .expect("an assignment")
            .unwrap()
            .unwrap();
        match i.msg {
            Some(pb::agent_instruction::Msg::Run(a)) => a,
            other => panic!("{other:?}"),
        }
    }
}

pub(crate) fn samples(a: &pb::RunAssignment, k: usize) -> pb::RunSamples {
    pb::RunSamples {
        experiment_id: a.experiment_id.clone(),
        run_index: a.run_index,
        t_s: (0..k).map(|i| i as f64 * 0.002).collect(),
        q_rad: vec![0.0; 4 * k],
        qd_rad_s: vec![0.0; 4 * k],
        tau_nm: vec![0.5; 4 * k],
        s: vec![0.0; 4 * k],
        k_star: vec![0.0; 4 * k],
        clipped: vec![false; 4 * k],
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_server_checks_agents_and_fails_a_run_whose_agent_disconnects() {
    let dir = data_dir("fake");
    let url = serve(&dir).await;
    // A Hello is checked, field by field.
    let mut bad = hello("arm 7");
    let e = fake_agent(&url, bad.clone()).await.err().unwrap();
    assert_eq!(e.code(), Code::InvalidArgument);
    assert!(
        e.message().starts_with("hello.arm: 'arm 7'"),
        "{}",
        e.message()
    );
    bad.arm = "ok".into();
    bad.rest_q_rad.pop();
    let e = fake_agent(&url, bad).await.err().unwrap();
    assert!(
        e.message().starts_with("hello.rest_q_rad: 4 finite values"),
        "{}",
        e.message()
    );
    // The numbers a run's timeout is planned from.
    for (edit, want) in [
        (
            (|h: &mut pb::AgentHello| h.settle_s = 61.0) as fn(&mut pb::AgentHello),
            "hello.settle_s: must be in [0, 60] s, got 61",
        ),
        (
            |h| h.run_margin_s = 0.0,
            "hello.run_margin_s: must be in (0, 600] s, got 0",
        ),
        (
            |h| h.run_margin_s = f64::NAN,
            "hello.run_margin_s: must be in (0, 600] s, got NaN",
        ),
    ] {
        let mut bad = hello("ok");
        edit(&mut bad);
        let e = fake_agent(&url, bad).await.err().unwrap();
        assert_eq!((e.code(), e.message()), (Code::InvalidArgument, want));
    }
    // A heartbeat that says ready while busy ends the agent's stream, naming the field.
    let mut liar = fake_agent(&url, hello("liar")).await.unwrap();
    liar.send(pb::agent_message::Msg::Heartbeat(pb::AgentHeartbeat {
        ready: true,
        phase: "running".into(),
        busy: true,
        q_rad: vec![0.0; 4],
    }))
    .await;
    let e = liar.rx.message().await.unwrap_err();
    assert_eq!(
        (e.code(), e.message()),
        (
            Code::InvalidArgument,
            "heartbeat.ready: true while busy (a run is in progress)"
        )
    );

    let mut agent = fake_agent(&url, hello("bench-arm")).await.unwrap();
    // One agent per arm.
    let e = fake_agent(&url, hello("bench-arm")).await.err().unwrap();
    assert_eq!(e.code(), Code::AlreadyExists, "{e:?}");

    let mut c = experiments(&url).await;
    let mut spec = arm_spec(1.0);
    spec.target = "bench-arm".into();
    // Samples that do not fit the arm fail the experiment with the field.
    let x = submit(&mut c, spec.clone()).await;
    agent.ready().await;
    let a = agent.assignment().await;
    assert_eq!(
        (a.experiment_id.as_str(), a.run_index, a.duration_s),
        (x.id.as_str(), 0, 1.0)
    );
    assert_eq!(a.start_q_rad, vec![0.0; 4]);
    assert!(a.trajectory.is_some() && a.controller.is_some());
    let mut short = samples(&a, 10);
    short.tau_nm.pop();
    agent.send(pb::agent_message::Msg::Samples(short)).await;
    let x = wait_until(&mut c, &x.id, "bad samples", finished).await;
    assert_eq!(state(&x), pb::ExperimentState::Failed);
    assert!(
        x.reason
            .contains("samples.tau_nm: 39 values for 10 samples"),
        "{}",
        x.reason
    );
    // (the server also told the agent to stop the run, and sends nothing else until the agent
    // has reported its end)
    let i = agent.rx.message().await.unwrap().unwrap();
    assert!(
        matches!(i.msg, Some(pb::agent_instruction::Msg::Cancel(_))),
        "{i:?}"
    );
    agent
        .send(run_finished(
            &a,
            false,
            "cancelled: the server refused its samples",
            0,
        ))
        .await;

    // A disconnect mid-run fails the experiment with the reason; it is never re-queued.
    let y = submit(&mut c, spec.clone()).await;
    let a = agent.assignment().await;
    assert_eq!(a.experiment_id, y.id);
    agent
        .send(pb::agent_message::Msg::Progress(pb::RunProgress {
            experiment_id: a.experiment_id.clone(),
            run_index: 0,
            phase: "run".into(),
            fraction: 0.5,
        }))
        .await;
    agent
        .send(pb::agent_message::Msg::Samples(samples(&a, 100)))
        .await;
    drop(agent);
    let y = wait_until(&mut c, &y.id, "disconnect", finished).await;
    assert_eq!(state(&y), pb::ExperimentState::Failed);
    assert!(
        y.reason
            .starts_with("agent for arm 'bench-arm' disconnected: "),
        "{}",
        y.reason
    );
    // A new agent for the arm gets nothing: the failed run is not retried.
    // (the old one's registration ends with its task, a moment after the experiment's end)
    let mut again = loop {
        match fake_agent(&url, hello("bench-arm")).await {
            Ok(a) => break a,
            Err(e) if e.code() == Code::AlreadyExists => {
                tokio::time::sleep(Duration::from_millis(20)).await
            }
            Err(e) => panic!("{e:?}"),
        }
    };
    again.ready().await;
    let nothing = tokio::time::timeout(Duration::from_millis(1500), again.rx.message()).await;
    assert!(nothing.is_err(), "{nothing:?}");
    let y = get(&mut c, &y.id).await;
    assert_eq!((state(&y), y.attempts), (pb::ExperimentState::Failed, 1));
    std::fs::remove_dir_all(&dir).unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_cancel_or_a_stop_ends_the_run_and_the_arm_waits_for_the_operator() {
    let dir = data_dir("cancel");
    let url = serve(&dir).await;
    let (agent, _stop) = start_agent(agent_config(&url, true, false)).await;
    let mut c = experiments(&url).await;
    let only = |kind: usize, duration_s: f64| {
        let mut s = arm_spec(duration_s);
        s.controllers = vec![s.controllers[kind].clone()];
        s
    };
    // Cancelled during the run itself (past the move to the start pose: 10 %).
    let x = submit(&mut c, only(0, 30.0)).await;
    wait_until(&mut c, &x.id, "the run under way", |e| {
        e.progress_percent > 15.0 || finished(e)
    })
    .await;
    c.cancel(pb::CancelExperimentRequest {
        experiment_id: x.id.clone(),
    })
    .await
    .unwrap();
    let x = wait_until(&mut c, &x.id, "cancelled", finished).await;
    assert_eq!(state(&x), pb::ExperimentState::Cancelled, "{x:?}");
    // The arm went back to rest and takes the next one.
    let y = submit(&mut c, only(0, 0.5)).await;
    let y = wait_until(&mut c, &y.id, "after a cancel", finished).await;
    assert_eq!(state(&y), pb::ExperimentState::Succeeded, "{y:?}");

    // A stop (here the operator's) fails the run with its reason ...
    let z = submit(&mut c, only(0, 30.0)).await;
    wait_until(&mut c, &z.id, "the run under way", |e| {
        e.progress_percent > 15.0 || finished(e)
    })
    .await;
    let answer = tokio::task::spawn_blocking(move || operator(agent, "/stop"))
        .await
        .unwrap();
    assert!(answer.starts_with("HTTP/1.1 200"), "{answer}");
    let z = wait_until(&mut c, &z.id, "stopped", finished).await;
    assert_eq!(state(&z), pb::ExperimentState::Failed, "{z:?}");
    assert!(z.reason.contains("the arm stopped: "), "{}", z.reason);
    // ... and nothing more runs until an operator arms the arm again.
    let w = submit(&mut c, only(0, 0.5)).await;
    tokio::time::sleep(Duration::from_millis(1500)).await;
    assert_eq!(
        state(&get(&mut c, &w.id).await),
        pb::ExperimentState::Queued
    );
    let answer = tokio::task::spawn_blocking(move || operator(agent, "/arm"))
        .await
        .unwrap();
    assert!(answer.starts_with("HTTP/1.1 200"), "{answer}");
    let w = wait_until(&mut c, &w.id, "after the arm", finished).await;
    assert_eq!(state(&w), pb::ExperimentState::Succeeded, "{w:?}");
    std::fs::remove_dir_all(&dir).unwrap();
}

/// A run whose trajectory leaves the agent's envelope is refused before anything moves: the
/// experiment fails naming the joint and the limit, the arm stays armed at rest (before, the
/// agent moved it until the supervisor's position limit stopped it).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_run_outside_the_envelope_is_refused_before_the_arm_moves() {
    let dir = data_dir("envelope");
    let url = serve(&dir).await;
    let mut cfg = agent_config(&url, true, true);
    // paper-benchmark swings joint 1 by ±0.5 rad; this envelope allows ±0.3.
    cfg.envelope.position_limits_rad[0] = (-0.3, 0.3);
    let (agent, _stop) = start_agent(cfg).await;
    let mut c = experiments(&url).await;
    let e = submit(&mut c, arm_spec(1.0)).await;
    let done = wait_until(&mut c, &e.id, "the arm's experiment ends", finished).await;
    assert_eq!(state(&done), pb::ExperimentState::Failed, "{done:?}");
    assert!(
        done.reason.contains("trajectory: joint 0 at t = 0.410 s is at 0.3002 rad, outside its envelope [-0.3, 0.3] rad"),
        "{}",
        done.reason
    );
    let (_, status) =
        torqued::edge::operator::request(&agent.to_string(), "GET", "/status", None).unwrap();
    // Still running: nothing drove joint 1 into the supervisor's position limit.
    assert!(status.contains("\"phase\":\"running\""), "{status}");
    std::fs::remove_dir_all(&dir).unwrap();
}

/// Issue 15 item 6: a progress that is not a number is refused — INVALID_ARGUMENT naming the
/// field, to the agent and in the experiment's reason — not written and failed as a store error.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_nan_progress_is_refused_with_the_field() {
    let dir = data_dir("nan");
    let url = serve(&dir).await;
    let mut agent = fake_agent(&url, hello("nan-arm")).await.unwrap();
    let mut c = experiments(&url).await;
    let mut spec = arm_spec(1.0);
    spec.target = "nan-arm".into();
    let x = submit(&mut c, spec).await;
    agent.ready().await;
    let a = agent.assignment().await;
    assert_eq!(a.experiment_id, x.id);
    // Past the server's progress interval (0.25 s), so this one would be written.
    tokio::time::sleep(Duration::from_millis(400)).await;
    agent
        .send(pb::agent_message::Msg::Progress(pb::RunProgress {
            experiment_id: a.experiment_id.clone(),
            run_index: 0,
            phase: "run".into(),
            fraction: f64::NAN,
        }))
        .await;
    // The run is cancelled, then the stream ends with the refusal.
    let refused = tokio::time::timeout(Duration::from_secs(10), async {
        loop {
            match agent.rx.message().await {
                Ok(Some(i)) => assert!(
                    matches!(i.msg, Some(pb::agent_instruction::Msg::Cancel(_))),
                    "{i:?}"
                ),
                Ok(None) => panic!("the stream ended without a status"),
                Err(status) => break status,
            }
        }
    })
    .await
    .expect("the server answers a NaN progress");
    assert_eq!(refused.code(), Code::InvalidArgument, "{refused:?}");
    assert!(
        refused.message().starts_with("progress.fraction: "),
        "{}",
        refused.message()
    );
    let x = wait_until(&mut c, &x.id, "NaN progress", finished).await;
    assert_eq!(state(&x), pb::ExperimentState::Failed);
    assert!(x.reason.contains("progress.fraction: "), "{}", x.reason);
    assert!(!x.reason.contains("store"), "{}", x.reason);
    assert!(x.progress_percent.is_finite(), "{x:?}");
    std::fs::remove_dir_all(&dir).unwrap();
}

//! Runs on an arm that go wrong on one side while the arm moves, against an in-process server:
//! one failure must not fail the experiments queued behind it, and each side times a run out —
//! the server (with a scripted agent that never ends its run), the agent (on simulated drives,
//! in lockstep, behind a proxy that stops answering its new connections) — issue 14 item 7.

use std::net::SocketAddr;
use std::path::Path;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use tonic::Code;
use torqued::closed_loop::Recording;
use torqued::experiment::store::{
    ListFilter, Record, RunRow, SqliteStore, State, Store, StoreError,
};
use torqued::server::experiments::{ExperimentOptions, Storage};
use torqued::server::{self, ServeOptions};
use torqued::wire::proto::v1 as pb;

use super::arm::{
    agent_config, arm_spec, beat, data_dir, experiments, fake_agent, finished, hello, run_finished,
    samples, start_agent, wait_until, FakeAgent,
};
use crate::common::experiments::{get, state, submit};

/// The server's SQLite store, except that the first progress write past `fail_above_percent`
/// fails (as a full disk or a lost database connection would): the server's arm task then
/// aborts the run it is in, on its own side, while the agent is moving the arm.
struct FailsOnce {
    inner: SqliteStore,
    fail_above_percent: f64,
    failed: AtomicBool,
}

impl Store for FailsOnce {
    fn submit(
        &self,
        owner: &str,
        spec: &pb::ExperimentSpec,
        runs_total: u32,
    ) -> Result<Record, StoreError> {
        self.inner.submit(owner, spec, runs_total)
    }
    fn get(&self, id: &str) -> Result<Option<Record>, StoreError> {
        self.inner.get(id)
    }
    fn list(&self, f: &ListFilter) -> Result<Vec<Record>, StoreError> {
        self.inner.list(f)
    }
    fn claim(&self, target: &str, now_ms: i64) -> Result<Option<Record>, StoreError> {
        self.inner.claim(target, now_ms)
    }
    fn next_start_ms(&self, target: &str) -> Result<Option<i64>, StoreError> {
        self.inner.next_start_ms(target)
    }
    fn set_progress(&self, id: &str, percent: f64) -> Result<bool, StoreError> {
        if percent > self.fail_above_percent && !self.failed.swap(true, Ordering::AcqRel) {
            return Err(StoreError::Corrupt("injected: the disk is full".into()));
        }
        self.inner.set_progress(id, percent)
    }
    fn add_run(
        &self,
        id: &str,
        run: &RunRow,
        series: &Recording,
        percent: f64,
    ) -> Result<(), StoreError> {
        self.inner.add_run(id, run, series, percent)
    }
    fn runs(&self, id: &str) -> Result<Vec<RunRow>, StoreError> {
        self.inner.runs(id)
    }
    fn series_header(
        &self,
        id: &str,
        index: u32,
    ) -> Result<Option<torqued::experiment::series::Header>, StoreError> {
        self.inner.series_header(id, index)
    }
    fn series_bytes(
        &self,
        id: &str,
        index: u32,
        offset: u64,
        len: usize,
    ) -> Result<Vec<u8>, StoreError> {
        self.inner.series_bytes(id, index, offset, len)
    }
    fn finish(&self, id: &str, state: State, reason: &str) -> Result<(), StoreError> {
        self.inner.finish(id, state, reason)
    }
    fn cancel(&self, id: &str) -> Result<Option<Record>, StoreError> {
        self.inner.cancel(id)
    }
    fn shared_running(&self, target: &str) -> Result<Vec<Record>, StoreError> {
        self.inner.shared_running(target)
    }
    fn claim_candidate(&self, id: &str, index: u32, worker: &str) -> Result<bool, StoreError> {
        self.inner.claim_candidate(id, index, worker)
    }
    fn renew_candidate(&self, id: &str, index: u32, worker: &str) -> Result<bool, StoreError> {
        self.inner.renew_candidate(id, index, worker)
    }
    fn add_candidate(&self, id: &str, run: &RunRow) -> Result<bool, StoreError> {
        self.inner.add_candidate(id, run)
    }
    fn finish_shared(&self, id: &str, state: State, reason: &str) -> Result<bool, StoreError> {
        self.inner.finish_shared(id, state, reason)
    }
    fn candidate_claims(&self, id: &str) -> Result<Vec<(u32, String, u32)>, StoreError> {
        self.inner.candidate_claims(id)
    }
}

/// A server on 127.0.0.1 with experiments in `dir` (on `store`, if given) and `margin` as its
/// margin on runs on an arm; its URL, its stop switch and its task.
async fn serve_with(
    dir: &Path,
    store: Option<Arc<dyn Store>>,
    margin: Duration,
) -> (
    String,
    tokio::sync::oneshot::Sender<()>,
    tokio::task::JoinHandle<()>,
) {
    let (listener, addr) = server::bind("127.0.0.1:0".parse().unwrap()).await.unwrap();
    let options = ServeOptions {
        experiments: Some(ExperimentOptions {
            storage: Storage::Sqlite {
                data_dir: dir.to_path_buf(),
            },
            workers: 1,
            admins: vec![],
            arm_run_margin: margin,
            arms: torqued::server::arms::ArmAccess::open(),
            limits: Default::default(),
        }),
        experiment_store: store,
        shutdown_grace: Duration::from_secs(1),
        ..Default::default()
    };
    let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
    let task = tokio::spawn(async move {
        server::serve_on(listener, options, async {
            let _ = stopped.await;
        })
        .await
        .unwrap();
    });
    (format!("http://{addr}"), stop, task)
}

/// One controller (DFONTSM-STA) on the paper's benchmark for `duration_s`.
fn one_run(name: &str, duration_s: f64) -> pb::ExperimentSpec {
    let mut s = arm_spec(duration_s);
    s.name = name.into();
    s.controllers.truncate(1);
    s
}

/// Three experiments queued for the arm; the server aborts the first on its own side in the
/// middle of its run (its store fails), so the agent is still bringing the arm back to rest when
/// the server is free again. Only the first may fail: the next two wait for the agent to be done
/// and then run. (Before, the server sent the second at once, the busy agent refused it — "the
/// agent is already running a run" — and the third went the same way.)
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_abort_on_the_server_fails_only_its_own_experiment() {
    let dir = data_dir("cascade");
    std::fs::create_dir_all(&dir).unwrap();
    let (sqlite, _) = SqliteStore::open(&dir).unwrap();
    let store = Arc::new(FailsOnce {
        inner: sqlite,
        // Past the move to the start pose (10 % of a one-run experiment): the run itself.
        fail_above_percent: 15.0,
        failed: AtomicBool::new(false),
    });
    let (url, _stop, _server) = serve_with(
        &dir,
        Some(store),
        torqued::experiment::arm_worker::DEFAULT_RUN_MARGIN,
    )
    .await;
    let (agent, _stop) = start_agent(agent_config(&url, true, false)).await;
    let mut c = experiments(&url).await;
    // Long enough (in lockstep about 20 times faster than real time) for progress to be written.
    let first = submit(&mut c, one_run("first", 60.0)).await;
    let second = submit(&mut c, one_run("second", 0.5)).await;
    let third = submit(&mut c, one_run("third", 0.5)).await;

    let first = wait_until(&mut c, &first.id, "first", finished).await;
    assert_eq!(state(&first), pb::ExperimentState::Failed, "{first:?}");
    assert!(
        first
            .reason
            .contains("the store failed: experiment store: injected: the disk is full"),
        "{}",
        first.reason
    );
    let mut next = Vec::new();
    for e in [second, third] {
        next.push(wait_until(&mut c, &e.id, "the next ones", finished).await);
    }
    for e in &next {
        assert_eq!(
            (state(e), e.runs_done, e.attempts),
            (pb::ExperimentState::Succeeded, 1, 1),
            "{:?}",
            next.iter()
                .map(|e| (state(e), &e.reason))
                .collect::<Vec<_>>()
        );
    }
    let (_, status) =
        torqued::edge::operator::request(&agent.to_string(), "GET", "/status", None).unwrap();
    assert!(status.contains("\"phase\":\"running\""), "{status}");
    std::fs::remove_dir_all(&dir).unwrap();
}

/// Heartbeats every 0.2 s saying what `busy` holds (busy with a run, or ready), so a scripted
/// agent stays connected while it lets a run hang.
fn keep_beating(
    tx: tokio::sync::mpsc::Sender<pb::AgentMessage>,
    busy: Arc<Mutex<bool>>,
) -> tokio::task::JoinHandle<()> {
    tokio::spawn(async move {
        loop {
            let b = *busy.lock().unwrap();
            let m = pb::AgentMessage { msg: Some(beat(b)) };
            if tx.send(m).await.is_err() {
                return;
            }
            tokio::time::sleep(Duration::from_millis(200)).await;
        }
    })
}

/// The next instruction to the scripted agent (bounded: a hang fails).
async fn instruction(agent: &mut FakeAgent) -> Result<pb::agent_instruction::Msg, tonic::Status> {
    let m = tokio::time::timeout(Duration::from_secs(120), agent.rx.message())
        .await
        .expect("an instruction");
    Ok(m?.expect("the stream goes on").msg.expect("an instruction"))
}

fn cancel_of(i: pb::agent_instruction::Msg) -> pb::CancelRun {
    match i {
        pb::agent_instruction::Msg::Cancel(c) => c,
        other => panic!("{other:?}"),
    }
}

/// A run that its agent does not end in time fails on the server with the timeout and how it
/// was planned, the agent is told to abort it, and the server sends nothing else while the run
/// is still the agent's: once the agent reports the run's end, the next experiment runs; when it
/// never does, the server ends the agent's stream after a bounded wait, and the experiments
/// queued meanwhile wait for an agent that can take them. The failures are in the store: a
/// restart finds them failed with their reasons, not "interrupted".
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_run_past_its_timeout_fails_on_the_server_and_the_next_waits_for_the_agent() {
    let dir = data_dir("server-timeout");
    let margin = Duration::from_secs(5);
    let (url, stop, server) = serve_with(&dir, None, margin).await;
    let mut h = hello("slow-arm");
    h.settle_s = 0.0;
    h.run_margin_s = 0.5;
    let mut agent = fake_agent(&url, h.clone()).await.unwrap();
    let busy = Arc::new(Mutex::new(false));
    let beats = keep_beating(agent.tx.clone(), busy.clone());
    let mut c = experiments(&url).await;
    let spec = |name: &str| {
        let mut s = arm_spec(0.5);
        s.name = name.into();
        s.target = "slow-arm".into();
        s.controllers.truncate(1);
        s
    };
    let x = submit(&mut c, spec("x")).await;
    let y = submit(&mut c, spec("y")).await;

    // x is sent, and then the agent goes quiet about it (heartbeats only, busy).
    let pb::agent_instruction::Msg::Run(a) = instruction(&mut agent).await.unwrap() else {
        panic!("a run first")
    };
    assert_eq!(a.experiment_id, x.id);
    *busy.lock().unwrap() = true;
    let cancel = cancel_of(instruction(&mut agent).await.unwrap());
    assert_eq!(
        (cancel.experiment_id.as_str(), cancel.run_index),
        (x.id.as_str(), 0)
    );
    assert!(
        cancel
            .reason
            .starts_with("timed out on the server: no end after "),
        "{}",
        cancel.reason
    );
    let x = wait_until(&mut c, &x.id, "x times out", finished).await;
    assert_eq!(state(&x), pb::ExperimentState::Failed, "{x:?}");
    // The plan: 0.5 s to the start pose (the shortest move), no settle, the 0.5 s run, 2.1 s
    // back from where the benchmark ends (0.8 sin(π/4) rad on joint 4 at 0.5 rad/s), twice the
    // agent's margin and the server's.
    assert_eq!(
        x.reason,
        "run 0 (DFONTSM-STA #1) on arm 'slow-arm': timed out on the server: no end after 9.1 s \
         (planned 3.1 s: 0.5 s to the start pose, 0 s settle, 0.5 s run, 2.1 s to rest, 0 s \
         settle; + twice the agent's margin of 0.5 s + the server's 5 s)"
    );
    // Even a heartbeat that says ready does not end x: its RunFinished does. Until then y waits.
    *busy.lock().unwrap() = false;
    let early = tokio::time::timeout(Duration::from_millis(500), agent.rx.message()).await;
    assert!(early.is_err(), "sent before the agent ended x: {early:?}");
    assert_eq!(
        state(&get(&mut c, &y.id).await),
        pb::ExperimentState::Queued
    );
    agent
        .send(run_finished(
            &a,
            false,
            &format!("cancelled: {}", cancel.reason),
            0,
        ))
        .await;
    let pb::agent_instruction::Msg::Run(b) = instruction(&mut agent).await.unwrap() else {
        panic!("y next")
    };
    assert_eq!(b.experiment_id, y.id);

    // y hangs too, and this time the agent never reports its end: the server waits, bounded,
    // then ends the agent's stream; z, submitted meanwhile, stays queued.
    *busy.lock().unwrap() = true;
    let cancel = cancel_of(instruction(&mut agent).await.unwrap());
    assert_eq!(cancel.experiment_id, y.id);
    let z = submit(&mut c, spec("z")).await;
    let gone = instruction(&mut agent).await.unwrap_err();
    assert_eq!(gone.code(), Code::DeadlineExceeded, "{gone:?}");
    // The way back from rest (0.5 s), no settle, both margins.
    assert_eq!(
        gone.message(),
        format!(
            "the agent did not report the end of run 0 of {} within 6.0 s of the server's abort",
            y.id
        )
    );
    beats.abort();
    drop(agent);
    let y = get(&mut c, &y.id).await;
    assert_eq!(state(&y), pb::ExperimentState::Failed, "{y:?}");
    assert!(y.reason.contains("timed out on the server"), "{}", y.reason);
    assert_eq!(
        state(&get(&mut c, &z.id).await),
        pb::ExperimentState::Queued
    );

    // The arm's next agent takes z (the old one's registration ends with its task).
    let mut again = loop {
        match fake_agent(&url, h.clone()).await {
            Ok(a) => break a,
            Err(e) if e.code() == Code::AlreadyExists => {
                tokio::time::sleep(Duration::from_millis(20)).await
            }
            Err(e) => panic!("{e:?}"),
        }
    };
    again.send(beat(false)).await;
    let pb::agent_instruction::Msg::Run(r) = instruction(&mut again).await.unwrap() else {
        panic!("z")
    };
    assert_eq!(r.experiment_id, z.id);
    let k = 251; // 0.5 s at 2 ms, both ends
    again
        .send(pb::agent_message::Msg::Samples(samples(&r, k)))
        .await;
    again.send(beat(false)).await;
    again.send(run_finished(&r, true, "", k as u64)).await;
    let z = wait_until(&mut c, &z.id, "z runs", finished).await;
    assert_eq!(state(&z), pb::ExperimentState::Succeeded, "{z:?}");

    // Durable: the store, opened again once the server is gone, has both timeouts.
    drop(again);
    let _ = stop.send(());
    server.await.unwrap();
    let (store, recovered) = SqliteStore::open(&dir).unwrap();
    assert!(recovered.interrupted.is_empty(), "{recovered:?}");
    for e in [&x, &y] {
        let r = store.get(&e.id).unwrap().unwrap();
        assert_eq!(
            (r.state, r.reason.as_str()),
            (State::Failed, e.reason.as_str())
        );
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

/// Relays TCP connections to `target` on threads, except that the next `stall` new ones are
/// accepted and then never answered: a server that has stopped answering new calls.
struct StallingProxy {
    url: String,
    accepted: Arc<AtomicUsize>,
    stall: Arc<AtomicUsize>,
}

fn stalling_proxy(target: SocketAddr) -> StallingProxy {
    let listener = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let url = format!("http://{}", listener.local_addr().unwrap());
    let (accepted, stall) = (Arc::new(AtomicUsize::new(0)), Arc::new(AtomicUsize::new(0)));
    let (a, st) = (accepted.clone(), stall.clone());
    std::thread::spawn(move || {
        let mut held = Vec::new();
        for conn in listener.incoming() {
            let Ok(inbound) = conn else { return };
            a.fetch_add(1, Ordering::AcqRel);
            if st
                .fetch_update(Ordering::AcqRel, Ordering::Acquire, |n| n.checked_sub(1))
                .is_ok()
            {
                held.push(inbound);
                continue;
            }
            let Ok(outbound) = std::net::TcpStream::connect(target) else {
                return;
            };
            for (mut from, mut to) in [
                (inbound.try_clone().unwrap(), outbound.try_clone().unwrap()),
                (outbound, inbound),
            ] {
                std::thread::spawn(move || {
                    let _ = std::io::copy(&mut from, &mut to);
                    let _ = to.shutdown(std::net::Shutdown::Write);
                });
            }
        }
    });
    StallingProxy {
        url,
        accepted,
        stall,
    }
}

/// The agent's own timeouts, on simulated drives: a run whose server stops answering (its new
/// connections hang) is aborted at its plan plus the agent's margin and the arm is brought back
/// to rest, armed, over a fresh connection; when the way back hangs too, the arm is quick-stopped
/// where it is once that way's plan and margin are over. (Before, the run waited for ever.) The
/// server's own margin is long here, so what the test sees is the agent's timeout.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_run_past_its_plan_is_aborted_by_the_agent_and_the_arm_brought_to_rest() {
    let dir = data_dir("agent-timeout");
    let (url, _stop, _server) = serve_with(&dir, None, Duration::from_secs(600)).await;
    let target: SocketAddr = url.trim_start_matches("http://").parse().unwrap();
    let proxy = stalling_proxy(target);
    let mut cfg = agent_config(&proxy.url, true, false);
    cfg.experiments.as_mut().unwrap().run_margin_s = 1.0;
    let (agent, _stop_agent) = start_agent(cfg).await;
    let mut c = experiments(&url).await;
    // The agent's two connections (its Control stream, its registration) are up.
    let start = std::time::Instant::now();
    while proxy.accepted.load(Ordering::Acquire) < 2 {
        assert!(
            start.elapsed() < Duration::from_secs(60),
            "the agent connects"
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    let one = |name: &str| {
        let mut s = arm_spec(0.5);
        s.name = name.into();
        s.controllers.truncate(1);
        s
    };

    // The run's connection hangs: aborted at 0.5 s to the start pose + 0.5 s settle + 0.5 s
    // run + 1 s margin (of the agent's clock); the way back has a connection of its own.
    proxy.stall.store(1, Ordering::Release);
    let e = submit(&mut c, one("stalled run")).await;
    let e = wait_until(&mut c, &e.id, "the agent's timeout", finished).await;
    assert_eq!(state(&e), pb::ExperimentState::Failed, "{e:?}");
    assert_eq!(
        e.reason,
        "run 0 (DFONTSM-STA #1) on arm 'sim-arm': timed out on the agent: the way to the start \
         pose and the run did not end within 2.500 s (0.500 s to the start pose, 0.5 s settle, \
         0.5 s run, a margin of 1 s); the arm went back to rest"
    );
    let (_, status) =
        torqued::edge::operator::request(&agent.to_string(), "GET", "/status", None).unwrap();
    assert!(status.contains("\"phase\":\"running\""), "{status}");
    // Armed and at rest: the next run goes through.
    let e = submit(&mut c, one("after")).await;
    let e = wait_until(&mut c, &e.id, "the next run", finished).await;
    assert_eq!(state(&e), pb::ExperimentState::Succeeded, "{e:?}");

    // The way back hangs too: a quick stop, once its 0.5 s + 0.5 s settle + 1 s are over.
    proxy.stall.store(2, Ordering::Release);
    let e = submit(&mut c, one("stalled way back")).await;
    let e = wait_until(&mut c, &e.id, "the agent's timeouts", finished).await;
    assert_eq!(state(&e), pb::ExperimentState::Failed, "{e:?}");
    assert!(
        e.reason.ends_with(
            "; then timed out on the agent: the way back to rest did not end within 2.000 s \
             (0.500 s to rest, 0.5 s settle, a margin of 1 s): the arm was quick-stopped where \
             it is"
        ),
        "{}",
        e.reason
    );
    let (_, status) =
        torqued::edge::operator::request(&agent.to_string(), "GET", "/status", None).unwrap();
    assert!(status.contains("\"phase\":\"stopped\""), "{status}");
    std::fs::remove_dir_all(&dir).unwrap();
}

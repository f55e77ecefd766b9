//! `torqued.v1.ExperimentService` against a real in-process server on 127.0.0.1 with a temporary
//! SQLite store: results against the simulator run directly, validation, ownership, the queue's
//! order, earliest start and cancellation.

use std::path::{Path, PathBuf};
use std::time::Duration;

use tonic::Code;
use torqued::client::{self, ClientConfig, ExperimentClient};
use torqued::experiment::plan::paper_comparison;
use torqued::reproduce::{self, ReproduceConfig};
use torqued::server::experiments::{ExperimentOptions, Storage};
use torqued::server::{self, auth::Tokens, ServeOptions};
use torqued::sim::SensorModel;
use torqued::trajectory::Case;
use torqued::wire::proto::v1 as pb;

use crate::common;
use common::experiments::{get, state, submit};

const TOKEN_A: &str = "token-of-lab-a-0123456789";
const TOKEN_B: &str = "token-of-lab-b-0123456789";
const TOKEN_ADMIN: &str = "token-of-the-admin-0123456789";

fn data_dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("torqued-exp-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

async fn serve(dir: &Path, tokens: Option<Tokens>, workers: usize) -> std::net::SocketAddr {
    let (listener, addr) = server::bind("127.0.0.1:0".parse().unwrap()).await.unwrap();
    let options = ServeOptions {
        tokens,
        experiments: Some(ExperimentOptions {
            storage: Storage::Sqlite {
                data_dir: dir.to_path_buf(),
            },
            workers,
            admins: vec!["admin".into()],
            arm_run_margin: torqued::experiment::arm_worker::DEFAULT_RUN_MARGIN,
            arms: torqued::server::arms::ArmAccess::open(),
            limits: Default::default(),
        }),
        ..Default::default()
    };
    tokio::spawn(server::serve_on(listener, options, std::future::pending()));
    addr
}

async fn connect(addr: std::net::SocketAddr, token: Option<&str>) -> ExperimentClient {
    let mut cfg = ClientConfig::plaintext(format!("http://{addr}"));
    cfg.token = token.map(str::to_string);
    client::experiments(&cfg).await.unwrap()
}

/// Every message of a Watch until the experiment is finished (bounded by a minute).
async fn watch(c: &mut ExperimentClient, id: &str) -> Vec<pb::Experiment> {
    crate::common::experiments::watch_all(c, id, Duration::from_secs(60)).await
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_experiment_runs_and_its_results_are_the_simulators_own() {
    let dir = data_dir("results");
    let addr = serve(&dir, None, 1).await;
    let mut c = connect(addr, None).await;
    let cfg = ClientConfig::plaintext(format!("http://{addr}"));
    assert!(client::is_serving(&cfg, server::EXPERIMENT_SERVICE)
        .await
        .unwrap());
    let duration_s = 0.6;
    let e = submit(&mut c, paper_comparison("paper-sim", duration_s)).await;
    assert_eq!(state(&e), pb::ExperimentState::Queued);
    assert_eq!((e.runs_total, e.owner.as_str()), (3, "anonymous"));
    let seen = watch(&mut c, &e.id).await;
    let last = seen.last().unwrap();
    assert_eq!(state(last), pb::ExperimentState::Succeeded, "{last:?}");
    assert_eq!((last.runs_done, last.progress_percent), (3, 100.0));
    // Progress never goes back, and the stream ends on the final state.
    for w in seen.windows(2) {
        assert!(w[1].progress_percent >= w[0].progress_percent, "{seen:?}");
    }
    assert!(seen
        .iter()
        .any(|x| state(x) == pb::ExperimentState::Running));

    // The same comparison run directly gives the same figures, to the bit.
    let mut case = Case::preset("paper-benchmark").unwrap();
    case.duration_s = duration_s;
    let direct = reproduce::run_all(
        &torqued::model::ArmModel::preset("paper-arm").unwrap(),
        &ReproduceConfig {
            case,
            gains: "paper-sim".into(),
            sensor: SensorModel::by_name("hall").unwrap(),
        },
    )
    .unwrap();
    let r = c
        .results(pb::ResultsRequest {
            experiment_id: e.id.clone(),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(r.runs.len(), 3);
    for (run, want) in r.runs.iter().zip(&direct) {
        let got = torqued::experiment::metrics_of(run.metrics.as_ref().unwrap());
        assert_eq!(got, want.metrics, "run {}", run.index);
        assert_eq!(run.warnings, want.warnings);
    }
    // Tables 7–9 laid out: joints × controllers, the mean of one repetition = the run's figure.
    assert_eq!(r.tables.len(), 3);
    assert_eq!(r.tables[1].columns, ["DFONTSM-STA", "FONTSM-STA", "FONTSM"]);
    assert_eq!(r.tables[1].rows[2].name, "Joint 3");
    assert_eq!(
        r.tables[1].rows[2].cells[0],
        format!("{:.4}", direct[0].metrics.chattering_nm[2])
    );
    assert_eq!(r.tables[2].rows[3].name, "distance");

    // The series: every sample, in chunks, as CSV.
    let mut s = c
        .series(pb::SeriesRequest {
            experiment_id: e.id.clone(),
            run_index: 2,
        })
        .await
        .unwrap()
        .into_inner();
    let mut csv = Vec::new();
    let mut chunks = 0;
    while let Some(chunk) = s.message().await.unwrap() {
        assert!(chunk.data.len() <= 64 * 1024);
        csv.extend(chunk.data);
        chunks += 1;
    }
    assert!(chunks > 1, "a 0.6 s run is more than one 64 KiB chunk");
    let rec = torqued::experiment::series::read_csv(std::str::from_utf8(&csv).unwrap()).unwrap();
    let want = &direct[2].recording;
    assert_eq!(rec.t_s.len(), want.t_s.len());
    for k in [0, 100, want.t_s.len() - 1] {
        for j in 0..4 {
            let tol = 1e-6 * want.tau_nm[k][j].abs().max(1.0);
            assert!(
                (rec.tau_nm[k][j] - want.tau_nm[k][j]).abs() <= tol,
                "k {k} j {j}"
            );
        }
    }
    let missing = c
        .series(pb::SeriesRequest {
            experiment_id: e.id.clone(),
            run_index: 7,
        })
        .await
        .unwrap_err();
    assert_eq!(missing.code(), Code::NotFound, "{missing}");
    assert!(missing.message().starts_with("run_index: "), "{missing}");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[tokio::test]
async fn a_bad_spec_is_refused_with_the_field_and_nothing_is_stored() {
    let dir = data_dir("invalid");
    let addr = serve(&dir, None, 1).await;
    let mut c = connect(addr, None).await;
    let mut spec = paper_comparison("paper-sim", 1.0);
    spec.controllers[1].gains = Some(pb::controller_spec::Gains::Preset("fast".into()));
    let err = c
        .submit(pb::SubmitExperimentRequest { spec: Some(spec) })
        .await
        .unwrap_err();
    assert_eq!(err.code(), Code::InvalidArgument);
    assert_eq!(
        err.message(),
        "spec.controllers[1].preset: unknown preset 'fast' (paper-sim, paper-experiment)"
    );
    // A real arm's spec has no simulator settings, and its name is checked.
    let mut arm = paper_comparison("paper-sim", 1.0);
    arm.target = "arm-1".into();
    let err = c
        .submit(pb::SubmitExperimentRequest {
            spec: Some(arm.clone()),
        })
        .await
        .unwrap_err();
    assert!(
        err.message()
            .starts_with("spec.sim: applies to target \"sim\" only"),
        "{err}"
    );
    arm.sim = None;
    arm.target = "arm/1".into();
    let err = c
        .submit(pb::SubmitExperimentRequest { spec: Some(arm) })
        .await
        .unwrap_err();
    assert!(
        err.message()
            .starts_with("spec.target: 'arm/1': '/' is not one of"),
        "{err}"
    );
    let err = c
        .submit(pb::SubmitExperimentRequest { spec: None })
        .await
        .unwrap_err();
    assert_eq!(err.message(), "spec: required");
    let listed = c
        .list(pb::ListExperimentsRequest::default())
        .await
        .unwrap()
        .into_inner();
    assert!(listed.experiments.is_empty(), "{listed:?}");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[tokio::test]
async fn a_caller_sees_and_cancels_only_its_own_experiments_unless_admin() {
    let dir = data_dir("owners");
    let tokens = Tokens::new(vec![
        ("lab-a".into(), TOKEN_A.into()),
        ("lab-b".into(), TOKEN_B.into()),
        ("admin".into(), TOKEN_ADMIN.into()),
    ])
    .unwrap();
    // No workers would be needed; one that finds the experiment waiting for its start time.
    let addr = serve(&dir, Some(tokens), 1).await;
    let mut a = connect(addr, Some(TOKEN_A)).await;
    let mut b = connect(addr, Some(TOKEN_B)).await;
    let mut admin = connect(addr, Some(TOKEN_ADMIN)).await;
    let mut later = paper_comparison("paper-sim", 1.0);
    later.not_before_unix_ms = torqued::experiment::store::now_ms() + 3_600_000;
    let e = submit(&mut a, later).await;
    assert_eq!(e.owner, "lab-a");
    let err = b
        .get(pb::GetExperimentRequest {
            experiment_id: e.id.clone(),
        })
        .await
        .unwrap_err();
    assert_eq!(err.code(), Code::NotFound);
    let err = b
        .cancel(pb::CancelExperimentRequest {
            experiment_id: e.id.clone(),
        })
        .await
        .unwrap_err();
    assert_eq!(err.code(), Code::NotFound);
    let mine = b
        .list(pb::ListExperimentsRequest::default())
        .await
        .unwrap()
        .into_inner();
    assert!(mine.experiments.is_empty());
    let err = b
        .list(pb::ListExperimentsRequest {
            owner: "lab-a".into(),
            ..Default::default()
        })
        .await
        .unwrap_err();
    assert_eq!(err.code(), Code::PermissionDenied);
    let all = admin
        .list(pb::ListExperimentsRequest::default())
        .await
        .unwrap()
        .into_inner();
    assert_eq!(all.experiments.len(), 1);
    // Waiting for its start time, it is still queued; the admin may cancel it.
    assert_eq!(
        state(&get(&mut a, &e.id).await),
        pb::ExperimentState::Queued
    );
    let c = admin
        .cancel(pb::CancelExperimentRequest {
            experiment_id: e.id.clone(),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(state(&c), pb::ExperimentState::Cancelled);
    let again = a
        .cancel(pb::CancelExperimentRequest {
            experiment_id: e.id.clone(),
        })
        .await
        .unwrap_err();
    assert_eq!(again.code(), Code::FailedPrecondition);
    std::fs::remove_dir_all(&dir).unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_queue_runs_by_priority_then_submission_and_cancels_a_running_experiment() {
    let dir = data_dir("order");
    let addr = serve(&dir, None, 1).await;
    let mut c = connect(addr, None).await;
    // One worker: the blocker runs while the rest queue behind it.
    let blocker = submit(&mut c, paper_comparison("paper-sim", 30.0)).await;
    let deadline = tokio::time::Instant::now() + Duration::from_secs(30);
    while state(&get(&mut c, &blocker.id).await) != pb::ExperimentState::Running {
        assert!(
            tokio::time::Instant::now() < deadline,
            "the blocker never started"
        );
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    let with = |priority: i32| {
        let mut s = paper_comparison("paper-sim", 0.1);
        s.controllers.truncate(1);
        s.priority = priority;
        s
    };
    let low = submit(&mut c, with(0)).await;
    let high = submit(&mut c, with(5)).await;
    let high2 = submit(&mut c, with(5)).await;
    let mut future = with(9);
    future.not_before_unix_ms = torqued::experiment::store::now_ms() + 3_600_000;
    let future = submit(&mut c, future).await;
    let cancelled = c
        .cancel(pb::CancelExperimentRequest {
            experiment_id: blocker.id.clone(),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(
        state(&cancelled),
        pb::ExperimentState::Running,
        "stops at its next progress point"
    );
    let end = watch(&mut c, &blocker.id).await;
    let end = end.last().unwrap();
    assert_eq!(state(end), pb::ExperimentState::Cancelled, "{end:?}");
    assert_eq!(end.reason, "cancelled by its owner");
    assert!(end.runs_done < 3);
    let order: Vec<pb::Experiment> = {
        let mut v = Vec::new();
        for e in [&high, &high2, &low] {
            v.push(watch(&mut c, &e.id).await.pop().unwrap());
        }
        v
    };
    for e in &order {
        assert_eq!(state(e), pb::ExperimentState::Succeeded, "{e:?}");
        assert_eq!(e.attempts, 1);
    }
    assert!(order[0].started_unix_ms <= order[1].started_unix_ms);
    assert!(
        order[1].finished_unix_ms <= order[2].started_unix_ms,
        "{order:?}"
    );
    assert!(order[0].started_unix_ms >= end.finished_unix_ms);
    // The one waiting for its start time has not run, whatever its priority.
    assert_eq!(
        state(&get(&mut c, &future.id).await),
        pb::ExperimentState::Queued
    );
    // Paging: newest first, two at a time, until the token runs out.
    let mut ids = Vec::new();
    let mut token = String::new();
    loop {
        let page = c
            .list(pb::ListExperimentsRequest {
                page_size: 2,
                page_token: token,
                ..Default::default()
            })
            .await
            .unwrap()
            .into_inner();
        ids.extend(page.experiments.into_iter().map(|e| e.id));
        token = page.next_page_token;
        if token.is_empty() {
            break;
        }
    }
    assert_eq!(
        ids,
        [&future.id, &high2.id, &high.id, &low.id, &blocker.id].map(String::clone)
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_graceful_stop_leaves_a_running_experiment_to_be_resumed() {
    let dir = data_dir("stop");
    let (listener, addr) = server::bind("127.0.0.1:0".parse().unwrap()).await.unwrap();
    let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
    let options = ServeOptions {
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
    let server = tokio::spawn(server::serve_on(listener, options, async {
        let _ = stopped.await;
    }));
    let mut c = connect(addr, None).await;
    let e = submit(&mut c, paper_comparison("paper-sim", 60.0)).await;
    let deadline = tokio::time::Instant::now() + Duration::from_secs(30);
    while state(&get(&mut c, &e.id).await) != pb::ExperimentState::Running {
        assert!(tokio::time::Instant::now() < deadline, "never started");
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    drop(c);
    stop.send(()).unwrap();
    // The run in flight stops at its next progress point; the server does not wait for it.
    tokio::time::timeout(Duration::from_secs(20), server)
        .await
        .expect("the server stops without waiting for the experiment")
        .unwrap()
        .unwrap();
    let reopened = dir.clone();
    let recovery = tokio::task::spawn_blocking(move || {
        torqued::experiment::store::SqliteStore::open(&reopened).map(|(_, r)| r)
    })
    .await
    .unwrap()
    .unwrap();
    assert_eq!(recovery.requeued, [e.id]);
    std::fs::remove_dir_all(&dir).unwrap();
}

#[tokio::test]
async fn without_a_data_directory_the_service_says_how_to_turn_it_on() {
    let (listener, addr) = server::bind("127.0.0.1:0".parse().unwrap()).await.unwrap();
    tokio::spawn(server::serve_on(
        listener,
        ServeOptions::default(),
        std::future::pending(),
    ));
    let mut c = connect(addr, None).await;
    let err = c
        .list(pb::ListExperimentsRequest::default())
        .await
        .unwrap_err();
    assert_eq!(err.code(), Code::FailedPrecondition);
    assert!(err.message().contains("--data-dir"), "{err}");
    let cfg = ClientConfig::plaintext(format!("http://{addr}"));
    assert!(!client::is_serving(&cfg, server::EXPERIMENT_SERVICE)
        .await
        .unwrap());
    assert!(client::is_serving(&cfg, "torqued.v1.ControlService")
        .await
        .unwrap());
}

/// A finished run whose series (`rows` samples of 4 joints) is written through the store, as a
/// worker would; its id. Opens and closes the store in `dir` (no server may hold it).
fn stored_series(dir: &Path, rows: usize) -> String {
    use torqued::closed_loop::Recording;
    use torqued::experiment::store::{now_ms, RunRow, SqliteStore, State, Store};
    let (store, _) = SqliteStore::open(dir).unwrap();
    let mut spec = paper_comparison("paper-sim", rows as f64 * 1e-3);
    spec.controllers.truncate(1);
    let rec = store.submit("anonymous", &spec, 1).unwrap();
    assert_eq!(store.claim("sim", now_ms()).unwrap().unwrap().id, rec.id);
    let joints = |k: usize, c: f64| {
        let mut a = [0.0; torqued::model::MAX_JOINTS];
        for (j, v) in a.iter_mut().enumerate().take(4) {
            *v = ((k * 7 + j) as f64 * 0.001 + c).sin();
        }
        a
    };
    let recording = Recording {
        dof: 4,
        period_s: 1e-3,
        t_s: (0..rows).map(|k| k as f64 * 1e-3).collect(),
        q_d: (0..rows).map(|k| joints(k, 0.1)).collect(),
        q: (0..rows).map(|k| joints(k, 0.2)).collect(),
        q_meas: (0..rows).map(|k| joints(k, 0.3)).collect(),
        tau_nm: (0..rows).map(|k| joints(k, 0.4)).collect(),
        s: (0..rows).map(|k| joints(k, 0.5)).collect(),
        k_star: vec![[0.0; torqued::model::MAX_JOINTS]; rows],
        clipped: vec![false; rows],
        tip_d_m: (0..rows).map(|k| [k as f64 * 1e-4, 0.25, 0.5]).collect(),
        tip_m: (0..rows).map(|k| [k as f64 * 2e-4, 0.125, 0.75]).collect(),
    };
    let run = RunRow {
        index: 0,
        controller: 0,
        repetition: 0,
        metrics_json: "{}".into(),
        warnings: vec![],
    };
    store.add_run(&rec.id, &run, &recording, 100.0).unwrap();
    store.finish(&rec.id, State::Succeeded, "").unwrap();
    rec.id
}

/// Issue 15 item 5: 600 Series readers that never read (HTTP/2 flow control stalls each once
/// its window is full) hold no blocking thread each, so Submit still answers within a second.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn six_hundred_series_readers_that_never_read_leave_submit_answering() {
    const READERS: usize = 600;
    // 30 streams a connection: under the server's default `max_streams_per_connection` (32),
    // so every reader holds a stream (with fewer connections the limit, a protection of its
    // own, would keep the rest waiting for a slot).
    const CONNECTIONS: usize = 20;
    assert!(READERS.div_ceil(CONNECTIONS) <= server::DEFAULT_MAX_STREAMS_PER_CONNECTION as usize);
    let dir = data_dir("stalled");
    // 4000 samples: ~1.1 MB of CSV, far more than a 64 KiB stream window or the 1 MiB of the
    // connection: every stream stalls part-way.
    let id = {
        let dir = dir.clone();
        tokio::task::spawn_blocking(move || stored_series(&dir, 4000))
            .await
            .unwrap()
    };
    let addr = serve(&dir, None, 1).await;
    let mut clients = Vec::new();
    for _ in 0..CONNECTIONS {
        let channel = tonic::transport::Endpoint::from_shared(format!("http://{addr}"))
            .unwrap()
            .initial_stream_window_size(64 * 1024)
            .initial_connection_window_size(1024 * 1024)
            .connect()
            .await
            .unwrap();
        clients.push(pb::experiment_service_client::ExperimentServiceClient::new(
            channel,
        ));
    }
    let mut opening = tokio::task::JoinSet::new();
    for k in 0..READERS {
        let mut c = clients[k % CONNECTIONS].clone();
        let id = id.clone();
        opening.spawn(async move {
            c.series(pb::SeriesRequest {
                experiment_id: id,
                run_index: 0,
            })
            .await
            .map(tonic::Response::into_inner)
        });
    }
    // Kept, never polled: each stream's receive window fills and the server cannot send more.
    let mut stalled = Vec::new();
    let deadline = tokio::time::Instant::now() + Duration::from_secs(20);
    while let Ok(Some(opened)) = tokio::time::timeout_at(deadline, opening.join_next()).await {
        stalled.push(opened.unwrap().unwrap());
    }
    let opened = stalled.len();
    // Let the stalls settle: every stream that got data has filled its window by now.
    tokio::time::sleep(Duration::from_millis(500)).await;

    let mut fresh = connect(addr, None).await;
    let mut later = paper_comparison("paper-sim", 0.2);
    later.not_before_unix_ms = torqued::experiment::store::now_ms() + 3_600_000;
    let t0 = std::time::Instant::now();
    let answered = tokio::time::timeout(
        Duration::from_secs(5),
        fresh.submit(pb::SubmitExperimentRequest { spec: Some(later) }),
    )
    .await;
    let took = t0.elapsed();
    eprintln!("{opened} stalled Series readers: Submit answered in {took:?}");
    assert!(
        matches!(answered, Ok(Ok(_))) && took < Duration::from_secs(1),
        "Submit with {opened} stalled readers: {answered:?} after {took:?}"
    );
    assert_eq!(opened, READERS, "every Series call is answered");

    // A stalled reader that starts reading gets the whole series, in order (the others go first:
    // what they left unread holds their connection's window).
    let mut s = stalled.pop().unwrap();
    drop(stalled);
    let mut csv = Vec::new();
    tokio::time::timeout(Duration::from_secs(30), async {
        while let Some(chunk) = s.message().await.unwrap() {
            assert!(chunk.data.len() <= 64 * 1024);
            csv.extend(chunk.data);
        }
    })
    .await
    .expect("a reader that reads again gets the rest");
    let file = dir.join("series").join(format!("{id}-0.tqs"));
    let mut want = Vec::new();
    torqued::experiment::series::write_csv(
        &torqued::experiment::series::read(&file).unwrap(),
        &mut want,
    )
    .unwrap();
    assert!(csv == want, "the streamed CSV is the file's");
    drop(clients);
    std::fs::remove_dir_all(&dir).unwrap();
}

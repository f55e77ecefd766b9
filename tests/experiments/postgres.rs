//! The experiment queue on a real PostgreSQL server, shared by several replicas: claims never
//! collide (`FOR UPDATE SKIP LOCKED`), an expired lease is taken over (hardware runs fail
//! instead), and two `torqued serve` instances serve one queue.
//!
//! These need a server: `bash .ci/run` starts one (tools/test-postgres.sh) and runs them with
//! `--ignored`; by hand:
//!
//! ```sh
//! eval "$(bash tools/test-postgres.sh start /tmp/torqued-pg)"
//! cargo test --test experiments_postgres -- --ignored
//! ```
//!
//! Each test works in a database of its own, created here and dropped at the end.

use std::collections::HashSet;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::Duration;

use torqued::client::{self, ClientConfig};
use torqued::experiment::plan::paper_comparison;
use torqued::experiment::store::{now_ms, PgStore, RunRow, State, Store, INTERRUPTED};
use torqued::server::experiments::{ExperimentOptions, Storage};
use torqued::server::{self, ServeOptions};
use torqued::wire::proto::v1 as pb;

const NEEDS: &str = "needs PostgreSQL: eval \"$(bash tools/test-postgres.sh start DIR)\" sets TORQUED_TEST_POSTGRES_URL";

/// A fresh database on the test server; dropped when this goes out of scope.
struct Database {
    admin_url: String,
    name: String,
    url: String,
}

impl Database {
    fn new() -> Self {
        static N: AtomicUsize = AtomicUsize::new(0);
        let base = std::env::var("TORQUED_TEST_POSTGRES_URL").unwrap_or_else(|_| panic!("{NEEDS}"));
        let name = format!(
            "torqued_t_{}_{}",
            std::process::id(),
            N.fetch_add(1, Ordering::Relaxed)
        );
        let (server, _) = base.rsplit_once('/').expect("a URL ending in /DATABASE");
        let admin_url = format!("{server}/postgres");
        let mut c = postgres::Client::connect(&admin_url, postgres::NoTls).unwrap();
        c.batch_execute(&format!("CREATE DATABASE {name}")).unwrap();
        Self {
            url: format!("{server}/{name}"),
            admin_url,
            name,
        }
    }
}

impl Drop for Database {
    fn drop(&mut self) {
        if let Ok(mut c) = postgres::Client::connect(&self.admin_url, postgres::NoTls) {
            let _ = c.batch_execute(&format!(
                "DROP DATABASE IF EXISTS {} WITH (FORCE)",
                self.name
            ));
        }
    }
}

fn short(name: &str) -> pb::ExperimentSpec {
    let mut s = paper_comparison("paper-sim", 0.2);
    s.name = name.into();
    s.controllers.truncate(1);
    s
}

#[test]
#[ignore = "needs PostgreSQL (bash .ci/run starts one)"]
fn two_replicas_never_claim_the_same_experiment() {
    let db = Database::new();
    let a = PgStore::connect(&db.url, Duration::from_secs(60)).unwrap();
    let b = PgStore::connect(&db.url, Duration::from_secs(60)).unwrap();
    let mut ids = HashSet::new();
    for k in 0..40 {
        ids.insert(a.submit("lab", &short(&format!("e{k}")), 1).unwrap().id);
    }
    let claim_all = |s: &PgStore| {
        let mut mine = Vec::new();
        while let Some(r) = s.claim("sim", now_ms()).unwrap() {
            assert_eq!(r.state, State::Running);
            mine.push(r.id);
        }
        mine
    };
    let (ma, mb) = std::thread::scope(|sc| {
        let ta = sc.spawn(|| claim_all(&a));
        let tb = sc.spawn(|| claim_all(&b));
        (ta.join().unwrap(), tb.join().unwrap())
    });
    let (sa, sb): (HashSet<_>, HashSet<_>) =
        (ma.iter().cloned().collect(), mb.iter().cloned().collect());
    assert_eq!(
        sa.len() + sb.len(),
        40,
        "a claim was made twice: {} + {}",
        ma.len(),
        mb.len()
    );
    assert!(sa.is_disjoint(&sb));
    assert_eq!(sa.union(&sb).cloned().collect::<HashSet<_>>(), ids);
    // Priority first, then submission order, on one replica alone.
    let c = PgStore::connect(&db.url, Duration::from_secs(60)).unwrap();
    let low = c.submit("lab", &short("low"), 1).unwrap();
    let mut hi = short("high");
    hi.priority = 3;
    let high = c.submit("lab", &hi, 1).unwrap();
    assert_eq!(c.claim("sim", now_ms()).unwrap().unwrap().id, high.id);
    assert_eq!(c.claim("sim", now_ms()).unwrap().unwrap().id, low.id);
}

#[test]
#[ignore = "needs PostgreSQL (bash .ci/run starts one)"]
fn an_expired_lease_is_taken_over_and_a_hardware_run_fails_instead() {
    let db = Database::new();
    let dying = PgStore::connect(&db.url, Duration::from_millis(200)).unwrap();
    let other = PgStore::connect(&db.url, Duration::from_secs(60)).unwrap();
    let sim = dying.submit("lab", &short("sim"), 1).unwrap();
    let mut on_arm = short("arm");
    on_arm.target = "arm-1".into();
    let arm = dying.submit("lab", &on_arm, 1).unwrap();
    assert_eq!(dying.claim("sim", now_ms()).unwrap().unwrap().id, sim.id);
    assert_eq!(dying.claim("arm-1", now_ms()).unwrap().unwrap().id, arm.id);
    // Within the lease nobody else may take it.
    assert!(other.claim("sim", now_ms()).unwrap().is_none());
    assert!(dying.set_progress(&sim.id, 10.0).unwrap());
    std::thread::sleep(Duration::from_millis(400));
    let taken = other.claim("sim", now_ms()).unwrap().expect("taken over");
    assert_eq!((taken.id.as_str(), taken.attempts), (sim.id.as_str(), 2));
    // The replica that lost the lease can no longer write progress or the end.
    assert!(!dying.set_progress(&sim.id, 50.0).unwrap());
    dying.finish(&sim.id, State::Failed, "late").unwrap();
    assert_eq!(other.get(&sim.id).unwrap().unwrap().state, State::Running);
    other.finish(&sim.id, State::Succeeded, "").unwrap();
    assert_eq!(other.get(&sim.id).unwrap().unwrap().state, State::Succeeded);
    let failed = other.get(&arm.id).unwrap().unwrap();
    assert_eq!(
        (failed.state, failed.reason.as_str()),
        (State::Failed, INTERRUPTED)
    );
}

/// A `torqued serve` on the database at `url` (a 10 s lease, no admins, arms open) with
/// `workers` workers, on an ephemeral loopback port.
async fn pg_server(url: &str, workers: usize) -> std::net::SocketAddr {
    let (listener, addr) = server::bind("127.0.0.1:0".parse().unwrap()).await.unwrap();
    let options = ServeOptions {
        experiments: Some(ExperimentOptions {
            storage: Storage::Postgres {
                url: url.to_string(),
                lease: Duration::from_secs(10),
            },
            workers,
            admins: vec![],
            arm_run_margin: torqued::experiment::arm_worker::DEFAULT_RUN_MARGIN,
            arms: torqued::server::arms::ArmAccess::open(),
            limits: Default::default(),
        }),
        ..Default::default()
    };
    tokio::spawn(server::serve_on(listener, options, std::future::pending()));
    addr
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
#[ignore = "needs PostgreSQL (bash .ci/run starts one)"]
async fn two_servers_share_one_queue() {
    // The synchronous client may not block a runtime thread: set up and drop off it.
    let db = tokio::task::spawn_blocking(Database::new).await.unwrap();
    let mut urls = Vec::new();
    for _ in 0..2 {
        let addr = pg_server(&db.url, 1).await;
        urls.push(format!("http://{addr}"));
    }
    let mut a = client::experiments(&ClientConfig::plaintext(urls[0].clone()))
        .await
        .unwrap();
    let mut b = client::experiments(&ClientConfig::plaintext(urls[1].clone()))
        .await
        .unwrap();
    let mut ids = Vec::new();
    for k in 0..6 {
        let e = a
            .submit(pb::SubmitExperimentRequest {
                spec: Some(short(&format!("shared {k}"))),
            })
            .await
            .unwrap()
            .into_inner();
        ids.push(e.id);
    }
    // Followed through the other server, which did not take the submissions.
    for id in &ids {
        let last = crate::common::experiments::watch_all(&mut b, id, Duration::from_secs(60))
            .await
            .pop()
            .expect("a Watch sends the experiment at least once");
        assert_eq!(
            last.state,
            pb::ExperimentState::Succeeded as i32,
            "{last:?}"
        );
        assert_eq!(last.attempts, 1);
        let via_a = a
            .results(pb::ResultsRequest {
                experiment_id: id.clone(),
            })
            .await
            .unwrap()
            .into_inner();
        let via_b = b
            .results(pb::ResultsRequest {
                experiment_id: id.clone(),
            })
            .await
            .unwrap()
            .into_inner();
        assert_eq!(via_a.runs, via_b.runs);
        assert_eq!(via_a.runs.len(), 1);
    }
    let mut series = b
        .series(pb::SeriesRequest {
            experiment_id: ids[0].clone(),
            run_index: 0,
        })
        .await
        .unwrap()
        .into_inner();
    let mut csv = Vec::new();
    while let Some(c) = series.message().await.unwrap() {
        csv.extend(c.data);
    }
    let rec = torqued::experiment::series::read_csv(std::str::from_utf8(&csv).unwrap()).unwrap();
    assert_eq!(rec.t_s.len(), 201);
    tokio::task::spawn_blocking(move || drop(db)).await.unwrap();
}

/// Issue 15 item 6: leases are compared on the database's clock. A replica whose wall clock runs
/// a minute ahead (lease 2 s) sees the other's fresh leases as fresh: it takes no simulated run
/// over (that would run it twice) and fails no hardware run.
#[test]
#[ignore = "needs PostgreSQL (bash .ci/run starts one)"]
fn a_replica_whose_clock_runs_ahead_takes_nothing_over() {
    let db = Database::new();
    let lease = Duration::from_secs(2);
    let holder = PgStore::connect(&db.url, lease).unwrap();
    let ahead = PgStore::connect(&db.url, lease)
        .unwrap()
        .with_clock_offset_ms(60_000);
    let sim = holder.submit("lab", &short("sim"), 1).unwrap();
    let mut on_arm = short("arm");
    on_arm.target = "arm-1".into();
    let arm = holder.submit("lab", &on_arm, 1).unwrap();
    assert_eq!(
        holder.claim("sim", holder.clock_ms()).unwrap().unwrap().id,
        sim.id
    );
    assert_eq!(
        holder
            .claim("arm-1", holder.clock_ms())
            .unwrap()
            .unwrap()
            .id,
        arm.id
    );
    assert!(holder.set_progress(&sim.id, 10.0).unwrap());
    // What the skewed replica's scheduler and arm task would do next.
    let taken = ahead.claim("sim", ahead.clock_ms()).unwrap();
    assert!(taken.is_none(), "a fresh lease was taken over: {taken:?}");
    assert!(ahead.claim("arm-1", ahead.clock_ms()).unwrap().is_none());
    let s = holder.get(&sim.id).unwrap().unwrap();
    assert_eq!((s.state, s.attempts), (State::Running, 1), "{s:?}");
    let a = holder.get(&arm.id).unwrap().unwrap();
    assert_eq!((a.state, a.reason.as_str()), (State::Running, ""), "{a:?}");
    // The holder still holds both.
    assert!(holder.set_progress(&sim.id, 20.0).unwrap());
    assert!(holder.set_progress(&arm.id, 20.0).unwrap());
}

/// Issue 15 item 6: a replica whose wall clock runs a minute behind renews its lease for the
/// lease time on the database's clock, not into the past: nobody takes its run over.
#[test]
#[ignore = "needs PostgreSQL (bash .ci/run starts one)"]
fn a_replica_whose_clock_runs_behind_keeps_its_lease() {
    let db = Database::new();
    let lease = Duration::from_secs(2);
    let behind = PgStore::connect(&db.url, lease)
        .unwrap()
        .with_clock_offset_ms(-60_000);
    let other = PgStore::connect(&db.url, lease).unwrap();
    let sim = behind.submit("lab", &short("sim"), 1).unwrap();
    assert_eq!(
        behind.claim("sim", behind.clock_ms()).unwrap().unwrap().id,
        sim.id
    );
    assert!(behind.set_progress(&sim.id, 10.0).unwrap());
    let run = torqued::experiment::store::RunRow {
        index: 0,
        controller: 0,
        repetition: 0,
        metrics_json: "{}".into(),
        warnings: vec![],
    };
    behind
        .add_run(
            &sim.id,
            &run,
            &torqued::closed_loop::Recording::default(),
            50.0,
        )
        .unwrap();
    let taken = other.claim("sim", other.clock_ms()).unwrap();
    assert!(taken.is_none(), "a renewed lease was taken over: {taken:?}");
    assert!(behind.set_progress(&sim.id, 60.0).unwrap());
    behind.finish(&sim.id, State::Succeeded, "").unwrap();
    let s = other.get(&sim.id).unwrap().unwrap();
    assert_eq!(
        (s.state, s.attempts, s.runs_done),
        (State::Succeeded, 1, 1),
        "{s:?}"
    );
    // And a lease that really ran out (on the database's clock) is still taken over.
    let late = behind.submit("lab", &short("late"), 1).unwrap();
    assert_eq!(
        behind.claim("sim", behind.clock_ms()).unwrap().unwrap().id,
        late.id
    );
    std::thread::sleep(lease + Duration::from_millis(500));
    let taken = other
        .claim("sim", other.clock_ms())
        .unwrap()
        .expect("taken over");
    assert_eq!((taken.id.as_str(), taken.attempts), (late.id.as_str(), 2));
}

/// Issue 15 item 6: Watch re-reads on its own timer. Another replica's change is seen within
/// seconds even while this server announces other experiments' changes every 100 ms (with a
/// timeout that each announcement restarted, it never re-read).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
#[ignore = "needs PostgreSQL (bash .ci/run starts one)"]
async fn watch_sees_another_replicas_change_while_others_are_announced() {
    let db = tokio::task::spawn_blocking(Database::new).await.unwrap();
    let addr = pg_server(&db.url, 1).await;
    let url = format!("http://{addr}");
    let mut c = client::experiments(&ClientConfig::plaintext(url.clone()))
        .await
        .unwrap();
    let mut spec = short("elsewhere");
    spec.target = "far-arm".into();
    spec.sim = None;
    let x = c
        .submit(pb::SubmitExperimentRequest { spec: Some(spec) })
        .await
        .unwrap()
        .into_inner();
    // Another replica (this test) runs it.
    let other = {
        let url = db.url.clone();
        let id = x.id.clone();
        tokio::task::spawn_blocking(move || {
            let other = PgStore::connect(&url, Duration::from_secs(10)).unwrap();
            assert_eq!(other.claim("far-arm", now_ms()).unwrap().unwrap().id, id);
            other
        })
        .await
        .unwrap()
    };
    let other = std::sync::Arc::new(other);
    let mut w = c
        .watch(pb::WatchExperimentRequest {
            experiment_id: x.id.clone(),
        })
        .await
        .unwrap()
        .into_inner();
    let first = w.message().await.unwrap().unwrap();
    assert_eq!(
        first.state,
        pb::ExperimentState::Running as i32,
        "{first:?}"
    );
    // Announcements of other experiments on this server: submit and cancel, every 100 ms.
    let flood = tokio::spawn(async move {
        let mut c = client::experiments(&ClientConfig::plaintext(url))
            .await
            .unwrap();
        loop {
            let mut spec = short("noise");
            spec.target = "noise-arm".into();
            spec.sim = None;
            let e = c
                .submit(pb::SubmitExperimentRequest { spec: Some(spec) })
                .await
                .unwrap()
                .into_inner();
            c.cancel(pb::CancelExperimentRequest {
                experiment_id: e.id,
            })
            .await
            .unwrap();
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
    });
    tokio::time::sleep(Duration::from_millis(300)).await;
    {
        let (other, id) = (other.clone(), x.id.clone());
        tokio::task::spawn_blocking(move || assert!(other.set_progress(&id, 42.0).unwrap()))
            .await
            .unwrap();
    }
    let t0 = std::time::Instant::now();
    let seen = tokio::time::timeout(Duration::from_secs(5), async {
        loop {
            let e = w.message().await.unwrap().unwrap();
            if e.progress_percent == 42.0 {
                return e;
            }
        }
    })
    .await;
    let took = t0.elapsed();
    flood.abort();
    // (the synchronous client may not be dropped on a runtime thread, not even by a panic)
    tokio::task::spawn_blocking(move || {
        drop(other);
        drop(db);
    })
    .await
    .unwrap();
    assert!(
        seen.is_ok(),
        "Watch never re-read while others were announced"
    );
    eprintln!("another replica's progress seen by Watch after {took:?}");
    assert!(took < Duration::from_secs(3), "{took:?}");
}

/// Issue 16 item 2: two `torqued serve` replicas (two workers each) on one database finish one
/// tuning job together: every candidate stored exactly once, none taken over from another
/// worker (so none run twice), both replicas scored some, and the job ends with what
/// `torqued::tune::run_local` finds with the same settings.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
#[ignore = "needs PostgreSQL (bash .ci/run starts one)"]
async fn two_servers_share_one_tuning_job() {
    use torqued::control::ControllerKind;
    use torqued::experiment::plan::tuning_job;
    let db = tokio::task::spawn_blocking(Database::new).await.unwrap();
    let mut urls = Vec::new();
    for _ in 0..2 {
        let addr = pg_server(&db.url, 2).await;
        urls.push(format!("http://{addr}"));
    }
    let mut a = client::experiments(&ClientConfig::plaintext(urls[0].clone()))
        .await
        .unwrap();
    let mut b = client::experiments(&ClientConfig::plaintext(urls[1].clone()))
        .await
        .unwrap();
    // Four generations of 11 runs of 10 s (≈ 0.2 s each here): long enough for the second
    // replica to join in.
    let spec = tuning_job(ControllerKind::DfontsmSta, "paper-sim", 44, 4, 10.0);
    let job = a
        .submit(pb::SubmitExperimentRequest {
            spec: Some(spec.clone()),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(job.runs_total, 44);
    // Followed through the other replica.
    let done = crate::tuning::finished(&mut b, &job.id).await;
    assert_eq!(
        done.state,
        pb::ExperimentState::Succeeded as i32,
        "{done:?}"
    );
    assert_eq!((done.runs_done, done.attempts), (44, 1), "{done:?}");
    let via_a = crate::tuning::results(&mut a, &job.id).await;
    let via_b = crate::tuning::results(&mut b, &job.id).await;
    assert_eq!(via_a.runs, via_b.runs);
    assert_eq!(via_a.tuned, via_b.tuned);
    let expected = crate::tuning::local(&spec).await;
    crate::tuning::check_against_local(&via_a, &expected, 44);

    let url = db.url.clone();
    let id = job.id.clone();
    let claims = tokio::task::spawn_blocking(move || {
        let store = PgStore::connect(&url, Duration::from_secs(10)).unwrap();
        store.candidate_claims(&id).unwrap()
    })
    .await
    .unwrap();
    assert_eq!(
        claims.iter().map(|c| c.0).collect::<Vec<_>>(),
        (0..44).collect::<Vec<u32>>()
    );
    assert!(
        claims.iter().all(|c| c.2 == 0),
        "a claim taken over: {claims:?}"
    );
    let replicas: HashSet<&str> = claims
        .iter()
        .map(|c| c.1.split_once('#').map_or(c.1.as_str(), |(r, _)| r))
        .collect();
    assert_eq!(
        replicas.len(),
        2,
        "both replicas scored candidates: {claims:?}"
    );
    tokio::task::spawn_blocking(move || drop(db)).await.unwrap();
}

/// A tuning job's candidate claims on PostgreSQL: one replica's live claim keeps the other out;
/// an expired one (its replica died) is taken over and counted; the candidate is stored once,
/// whoever finishes; any replica may end the job, once.
#[test]
#[ignore = "needs PostgreSQL (bash .ci/run starts one)"]
fn a_candidate_claim_is_exclusive_until_it_expires_and_a_takeover_is_counted() {
    let db = Database::new();
    let dying = PgStore::connect(&db.url, Duration::from_secs(60)).unwrap();
    let other = PgStore::connect(&db.url, Duration::from_secs(60)).unwrap();
    let mut spec = short("tune");
    spec.tune = Some(pb::TuneSpec {
        budget: 22,
        ..Default::default()
    });
    let job = dying.submit("lab", &spec, 22).unwrap();
    assert!(
        !dying.claim_candidate(&job.id, 0, "w0").unwrap(),
        "queued: nothing to claim"
    );
    assert_eq!(dying.claim("sim", now_ms()).unwrap().unwrap().id, job.id);
    // Running and shared: the other replica sees it and helps, without claiming it.
    assert_eq!(other.shared_running("sim").unwrap()[0].id, job.id);
    assert!(other.claim("sim", now_ms()).unwrap().is_none());
    assert!(dying.claim_candidate(&job.id, 0, "w0").unwrap());
    assert!(
        !other.claim_candidate(&job.id, 0, "w0").unwrap(),
        "live elsewhere"
    );
    assert!(other.claim_candidate(&job.id, 1, "w0").unwrap());
    assert!(dying.renew_candidate(&job.id, 0, "w0").unwrap());
    assert!(
        !other.renew_candidate(&job.id, 0, "w0").unwrap(),
        "not its claim"
    );
    // The first replica dies: its claim runs out (set here rather than waited for).
    let mut c = postgres::Client::connect(&db.url, postgres::NoTls).unwrap();
    c.execute(
        "UPDATE candidate_claims SET expires_ms = 0 WHERE experiment_id = $1 AND idx = 0",
        &[&job.id],
    )
    .unwrap();
    assert!(
        other.claim_candidate(&job.id, 0, "w1").unwrap(),
        "taken over"
    );
    assert!(!dying.renew_candidate(&job.id, 0, "w0").unwrap(), "lost");
    let row = |index| RunRow {
        index,
        controller: 0,
        repetition: 0,
        metrics_json: "{}".into(),
        warnings: vec![],
    };
    assert!(other.add_candidate(&job.id, &row(0)).unwrap());
    assert!(
        !dying.add_candidate(&job.id, &row(0)).unwrap(),
        "stored once"
    );
    let claims = other.candidate_claims(&job.id).unwrap();
    assert_eq!(claims.len(), 2);
    assert_eq!(
        (claims[0].0, claims[0].2),
        (0, 1),
        "one takeover: {claims:?}"
    );
    assert!(claims[0].1.starts_with(other.replica()), "{claims:?}");
    assert!(claims[0].1.ends_with("#w1"), "{claims:?}");
    let rec = other.get(&job.id).unwrap().unwrap();
    assert_eq!(rec.runs_done, 1);
    assert!(
        other.series_header(&job.id, 0).unwrap().is_none(),
        "no series"
    );
    // Either replica may end it, once; then nothing more is claimed or stored.
    assert!(other.finish_shared(&job.id, State::Succeeded, "").unwrap());
    assert!(!dying.finish_shared(&job.id, State::Failed, "late").unwrap());
    assert!(!dying.claim_candidate(&job.id, 2, "w0").unwrap());
    assert!(!dying.add_candidate(&job.id, &row(2)).unwrap());
    let rec = dying.get(&job.id).unwrap().unwrap();
    assert_eq!((rec.state, rec.progress_percent), (State::Succeeded, 100.0));
}

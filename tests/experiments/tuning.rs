//! Tuning jobs on the queue (`spec.tune`) against a real in-process server with a SQLite store:
//! the job scores its whole budget, the same seed gives the same candidates, and the queue finds
//! what `torqued::tune::run_local` finds with the same settings; a bad spec is refused naming
//! the field; a cancel stops it. (A SIGKILL mid-job: `durability`; two replicas on one job:
//! `postgres`.)

use std::path::{Path, PathBuf};
use std::time::Duration;

use tonic::Code;
use torqued::client::{self, ClientConfig, ExperimentClient};
use torqued::control::ControllerKind;
use torqued::experiment::plan::{self, tuning_job};
use torqued::server::experiments::{ExperimentOptions, Storage};
use torqued::server::{self, ServeOptions};
use torqued::tune;
use torqued::wire::convert;
use torqued::wire::proto::v1 as pb;

use crate::common::experiments::{get, state, submit};

fn data_dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("torqued-tune-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

async fn serve(dir: &Path, workers: usize) -> ExperimentClient {
    let (listener, addr) = server::bind("127.0.0.1:0".parse().unwrap()).await.unwrap();
    let options = ServeOptions {
        experiments: Some(ExperimentOptions {
            storage: Storage::Sqlite {
                data_dir: dir.to_path_buf(),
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
    client::experiments(&ClientConfig::plaintext(format!("http://{addr}")))
        .await
        .unwrap()
}

/// Follows `id` until it is finished (a Watch, bounded by two minutes); the last message.
pub async fn finished(c: &mut ExperimentClient, id: &str) -> pb::Experiment {
    crate::common::experiments::watch_all(c, id, Duration::from_secs(120))
        .await
        .pop()
        .expect("a Watch sends the experiment at least once")
}

pub async fn results(c: &mut ExperimentClient, id: &str) -> pb::ExperimentResults {
    c.results(pb::ResultsRequest {
        experiment_id: id.into(),
    })
    .await
    .unwrap()
    .into_inner()
}

/// Budget 22 (two generations of 11 in 12 dimensions), 0.5 s runs.
pub fn small_job(seed: u64) -> pb::ExperimentSpec {
    tuning_job(ControllerKind::DfontsmSta, "paper-sim", 22, seed, 0.5)
}

/// What `torqued tune` finds here with the spec's settings.
pub async fn local(spec: &pb::ExperimentSpec) -> tune::Tuned {
    let p = plan::plan(spec).unwrap();
    tokio::task::spawn_blocking(move || {
        let t = p.tune.unwrap();
        tune::run_local(&t.problem, &t.settings, 1, &mut |_| {}).unwrap()
    })
    .await
    .unwrap()
}

/// Every candidate of `r` is stored once, in index order, and the tuned gains are the run's
/// best as `run_local` finds them.
pub fn check_against_local(r: &pb::ExperimentResults, expected: &tune::Tuned, runs_total: usize) {
    let indices: Vec<u32> = r.runs.iter().map(|x| x.index).collect();
    assert_eq!(indices, (0..runs_total as u32).collect::<Vec<_>>());
    let t = r
        .tuned
        .as_ref()
        .expect("a succeeded tuning job has tuned gains");
    assert_eq!(t.run_index as usize, expected.index);
    assert_eq!(t.objective, expected.objective);
    assert_eq!(
        t.controller.as_ref(),
        Some(&convert::gains_to_proto(&expected.gains))
    );
    assert_eq!(r.runs[expected.index].candidate, expected.x);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_tuning_job_scores_its_budget_and_finds_what_tune_finds_locally() {
    let dir = data_dir("budget");
    let mut c = serve(&dir, 2).await;
    let spec = small_job(5);
    let a = submit(&mut c, spec.clone()).await;
    assert_eq!(a.runs_total, 22);
    let b = submit(&mut c, spec.clone()).await;
    let a = finished(&mut c, &a.id).await;
    let b = finished(&mut c, &b.id).await;
    for e in [&a, &b] {
        assert_eq!(state(e), pb::ExperimentState::Succeeded, "{e:?}");
        assert_eq!(
            (e.runs_done, e.runs_total, e.attempts),
            (22, 22, 1),
            "{e:?}"
        );
        assert_eq!(e.progress_percent, 100.0);
    }
    let (ra, rb) = (results(&mut c, &a.id).await, results(&mut c, &b.id).await);
    // The same seed: the same candidates, scored to the same bits, by whichever worker.
    let objectives =
        |r: &pb::ExperimentResults| -> Vec<f64> { r.runs.iter().map(|x| x.objective).collect() };
    assert_eq!(objectives(&ra), objectives(&rb));
    assert_eq!(ra.tuned, rb.tuned);
    let expected = local(&spec).await;
    check_against_local(&ra, &expected, 22);
    // The second generation differs from the first (the optimiser was told the first's scores).
    assert_ne!(ra.runs[0].candidate, ra.runs[11].candidate);
    assert_eq!(ra.runs[11].repetition, 1, "generation of candidate 11");
    let titles: Vec<&str> = ra.tables.iter().map(|t| t.title.as_str()).collect();
    assert_eq!(
        titles,
        [
            "Tuning (CMA-ES)",
            "Tuned gains",
            "Convergence time (s)",
            "Chattering index |tau|max (N·m)",
            "Terminal RMSE (mm)"
        ]
    );
    // The best candidate's terminal RMSE is the one `run_local` measured.
    let rmse = &ra.tables[4].rows[3];
    assert_eq!(
        rmse.cells[0],
        format!(
            "{:.4}",
            expected.figures.as_ref().unwrap().terminal_rmse_mm.distance
        )
    );
    // Another seed searches elsewhere.
    let other = submit(&mut c, small_job(6)).await;
    let other = finished(&mut c, &other.id).await;
    assert_eq!(state(&other), pb::ExperimentState::Succeeded);
    let ro = results(&mut c, &other.id).await;
    assert_ne!(ro.runs[0].candidate, ra.runs[0].candidate);
    // No series is kept for a candidate.
    let err = c
        .series(pb::SeriesRequest {
            experiment_id: a.id.clone(),
            run_index: 0,
        })
        .await;
    let err = match err {
        Err(e) => e,
        Ok(s) => s.into_inner().message().await.unwrap_err(),
    };
    assert_eq!(err.code(), Code::NotFound, "{err:?}");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_bad_tuning_spec_is_refused_naming_the_field_and_a_cancel_stops_a_job() {
    let dir = data_dir("refused");
    let mut c = serve(&dir, 1).await;
    let refused = |f: &dyn Fn(&mut pb::ExperimentSpec)| {
        let mut s = small_job(1);
        f(&mut s);
        let mut c = c.clone();
        async move {
            c.submit(pb::SubmitExperimentRequest { spec: Some(s) })
                .await
                .unwrap_err()
        }
    };
    let e = refused(&|s| s.tune.as_mut().unwrap().budget = 3).await;
    assert_eq!(e.code(), Code::InvalidArgument);
    assert!(
        e.message()
            .starts_with("spec.tune.budget: 3 runs is less than one generation"),
        "{e:?}"
    );
    let e = refused(&|s| {
        let again = s.controllers[0].clone();
        s.controllers.push(again);
    })
    .await;
    assert!(e.message().starts_with("spec.controllers: "), "{e:?}");
    let e = refused(&|s| s.tune.as_mut().unwrap().sigma0 = f64::INFINITY).await;
    assert!(e.message().starts_with("spec.tune.sigma0: "), "{e:?}");
    // Nothing was queued by the refusals.
    let listed = c
        .list(pb::ListExperimentsRequest::default())
        .await
        .unwrap()
        .into_inner();
    assert!(listed.experiments.is_empty());

    // A long job, cancelled once it has scored something: it stops, cancelled, keeping what it
    // stored.
    let long = submit(
        &mut c,
        tuning_job(ControllerKind::FontsmSta, "paper-sim", 110, 1, 5.0),
    )
    .await;
    let deadline = tokio::time::Instant::now() + Duration::from_secs(60);
    while get(&mut c, &long.id).await.runs_done < 1 {
        assert!(
            tokio::time::Instant::now() < deadline,
            "no candidate scored"
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    c.cancel(pb::CancelExperimentRequest {
        experiment_id: long.id.clone(),
    })
    .await
    .unwrap();
    let end = finished(&mut c, &long.id).await;
    assert_eq!(state(&end), pb::ExperimentState::Cancelled, "{end:?}");
    assert!(end.runs_done >= 1 && end.runs_done < 110, "{end:?}");
    let r = results(&mut c, &long.id).await;
    assert_eq!(r.runs.len() as u32, end.runs_done);
    std::fs::remove_dir_all(&dir).unwrap();
}

//! Nothing accepted is lost: `torqued serve` is killed with SIGKILL while one experiment runs and
//! others wait, then restarted on the same data directory. Every experiment is still there; the
//! simulated one in flight is queued again and resumes after its last stored run; a run on a real
//! arm that was in flight is failed ("interrupted"), never retried.

use std::path::Path;
use std::process::Child;
use std::time::{Duration, SystemTime};

use torqued::client::{self, ClientConfig, ExperimentClient};
use torqued::experiment::plan::paper_comparison;
use torqued::experiment::store::{SqliteStore, Store, INTERRUPTED};
use torqued::wire::proto::v1 as pb;

use crate::common;
use common::experiments::get;

/// Starts `torqued serve` on an ephemeral port with this data directory; its URL.
fn serve(dir: &Path, log: &Path) -> (Child, String) {
    common::serve(
        &[
            "--experiment-workers".as_ref(),
            "1".as_ref(),
            "--data-dir".as_ref(),
            dir.as_os_str(),
        ],
        std::fs::File::create(log).unwrap().into(),
    )
}

/// Polls until `done` holds (at most a minute).
async fn until(
    c: &mut ExperimentClient,
    id: &str,
    done: impl Fn(&pb::Experiment) -> bool,
) -> pb::Experiment {
    let deadline = tokio::time::Instant::now() + Duration::from_secs(60);
    loop {
        let e = get(c, id).await;
        if done(&e) {
            return e;
        }
        assert!(
            tokio::time::Instant::now() < deadline,
            "gave up waiting: {e:?}"
        );
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
}

fn is(e: &pb::Experiment, s: pb::ExperimentState) -> bool {
    e.state == s as i32
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_sigkilled_server_loses_nothing_it_accepted() {
    let dir = std::env::temp_dir().join(format!("torqued-durability-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let (mut first, url) = serve(&dir.join("data"), &dir.join("serve1.log"));
    let mut c = client::experiments(&ClientConfig::plaintext(url))
        .await
        .unwrap();
    let submit = |spec| {
        let mut c = c.clone();
        async move {
            c.submit(pb::SubmitExperimentRequest { spec: Some(spec) })
                .await
                .unwrap()
                .into_inner()
        }
    };
    // Long enough that the kill lands inside its second run, whatever the machine's speed.
    let long = submit(paper_comparison("paper-sim", 20.0)).await;
    let short = |name: &str| {
        let mut s = paper_comparison("paper-sim", 0.2);
        s.name = name.into();
        s.controllers.truncate(1);
        s
    };
    let b = submit(short("b")).await;
    let c2 = submit(short("c")).await;
    let mut later = short("later");
    later.not_before_unix_ms = torqued::experiment::store::now_ms() + 3_600_000;
    let later = submit(later).await;
    let running = until(&mut c, &long.id, |e| e.runs_done >= 1).await;
    assert!(is(&running, pb::ExperimentState::Running), "{running:?}");
    first.kill().unwrap();
    first.wait().unwrap();
    let killed_at = SystemTime::now();

    // Put a real-arm run in flight as the server's agent service would have (no agent needed).
    let arm = {
        let (store, _) = SqliteStore::open(&dir.join("data")).unwrap();
        let mut spec = short("on the arm");
        spec.target = "arm-1".into();
        let rec = store.submit("anonymous", &spec, 1).unwrap();
        store
            .claim("arm-1", torqued::experiment::store::now_ms())
            .unwrap();
        rec.id
    };

    let (mut second, url) = serve(&dir.join("data"), &dir.join("serve2.log"));
    let mut c = client::experiments(&ClientConfig::plaintext(url))
        .await
        .unwrap();
    let arm = get(&mut c, &arm).await;
    assert!(is(&arm, pb::ExperimentState::Failed), "{arm:?}");
    assert_eq!(arm.reason, INTERRUPTED);
    let long = until(&mut c, &long.id, |e| is(e, pb::ExperimentState::Succeeded)).await;
    assert_eq!((long.attempts, long.runs_done), (2, 3), "{long:?}");
    // Its first run was stored before the kill and not run again.
    let first_series = dir
        .join("data")
        .join("series")
        .join(format!("{}-0.tqs", long.id));
    let written = std::fs::metadata(&first_series)
        .unwrap()
        .modified()
        .unwrap();
    assert!(
        written < killed_at,
        "run 0 was simulated again after the restart"
    );
    for id in [&b.id, &c2.id] {
        let e = until(&mut c, id, |e| is(e, pb::ExperimentState::Succeeded)).await;
        assert_eq!(e.attempts, 1, "{e:?}");
    }
    assert!(is(
        &get(&mut c, &later.id).await,
        pb::ExperimentState::Queued
    ));
    let all = c
        .list(pb::ListExperimentsRequest::default())
        .await
        .unwrap()
        .into_inner()
        .experiments;
    assert_eq!(all.len(), 5, "{all:?}");
    let log = std::fs::read_to_string(dir.join("serve2.log")).unwrap();
    assert!(log.contains("experiment store open"), "{log}");
    assert!(
        log.contains(&long.id),
        "the restart names what it re-queued: {log}"
    );
    second.kill().unwrap();
    second.wait().unwrap();
    std::fs::remove_dir_all(&dir).unwrap();
}

/// Waits (bounded) for a child to exit; `None` if it is still running after `limit`.
fn exited_within(child: &mut Child, limit: Duration) -> Option<std::process::ExitStatus> {
    let deadline = std::time::Instant::now() + limit;
    loop {
        if let Some(status) = child.try_wait().unwrap() {
            return Some(status);
        }
        if std::time::Instant::now() > deadline {
            return None;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// Issue 15 item 6: a second `torqued serve` on a data directory another one serves is refused
/// (the lock file), naming the directory and the other process — it does not run recovery, which
/// would fail the first server's run on hardware as "interrupted".
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_second_server_on_the_same_data_dir_is_refused() {
    let dir = std::env::temp_dir().join(format!("torqued-lock-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let data = dir.join("data");
    let (mut first, url) = serve(&data, &dir.join("serve1.log"));
    // A run in flight on an arm of the first server (a scripted agent holds it).
    let mut agent = crate::arm::fake_agent(&url, crate::arm::hello("lock-arm"))
        .await
        .unwrap();
    let mut c = client::experiments(&ClientConfig::plaintext(url))
        .await
        .unwrap();
    let mut spec = crate::arm::arm_spec(1.0);
    spec.target = "lock-arm".into();
    let x = c
        .submit(pb::SubmitExperimentRequest { spec: Some(spec) })
        .await
        .unwrap()
        .into_inner();
    agent.ready().await;
    assert_eq!(agent.assignment().await.experiment_id, x.id);
    assert!(is(&get(&mut c, &x.id).await, pb::ExperimentState::Running));

    let log = dir.join("serve2.log");
    let mut second = std::process::Command::new(env!("CARGO_BIN_EXE_torqued"))
        .args(["serve", "--listen", "127.0.0.1:0", "--data-dir"])
        .arg(&data)
        .stdout(std::process::Stdio::null())
        .stderr(std::fs::File::create(&log).unwrap())
        .spawn()
        .unwrap();
    let status = exited_within(&mut second, Duration::from_secs(20));
    if status.is_none() {
        second.kill().unwrap();
        second.wait().unwrap();
    }
    let said = std::fs::read_to_string(&log).unwrap();
    let now = get(&mut c, &x.id).await;
    assert!(
        is(&now, pb::ExperimentState::Running),
        "the second server changed the first one's run: {now:?}\n{said}"
    );
    let status = status.unwrap_or_else(|| panic!("the second server runs:\n{said}"));
    assert!(!status.success(), "{status:?}\n{said}");
    assert!(said.contains(&data.display().to_string()), "{said}");
    assert!(said.contains(&format!("pid {}", first.id())), "{said}");
    first.kill().unwrap();
    first.wait().unwrap();
    std::fs::remove_dir_all(&dir).unwrap();
}

/// Issue 15 item 6: a series file is synced, renamed into place, and then its directory is
/// synced (without the last, a power cut can lose the rename while the row naming the file is
/// committed). Checked on the real server's system calls with strace.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_series_file_is_renamed_into_place_then_its_directory_synced() {
    let strace_works = std::process::Command::new("strace")
        .args(["-f", "-qq", "-e", "trace=none", "true"])
        .status()
        .is_ok_and(|s| s.success());
    if !strace_works {
        eprintln!("skipped: needs strace (and ptrace) to watch the server's system calls");
        return;
    }
    let dir = std::env::temp_dir().join(format!("torqued-dirsync-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let data = dir.join("data");
    let trace = dir.join("strace.log");
    let mut strace = std::process::Command::new("strace")
        .args(["-f", "-qq", "--seccomp-bpf", "-e"])
        .arg("trace=openat,rename,renameat,renameat2,fsync,fdatasync")
        .arg("-o")
        .arg(&trace)
        .arg(env!("CARGO_BIN_EXE_torqued"))
        .args([
            "serve",
            "--listen",
            "127.0.0.1:0",
            "--experiment-workers",
            "1",
        ])
        .arg("--data-dir")
        .arg(&data)
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let mut line = String::new();
    std::io::BufRead::read_line(
        &mut std::io::BufReader::new(strace.stdout.take().unwrap()),
        &mut line,
    )
    .unwrap();
    let url = format!(
        "http://{}",
        line.trim()
            .strip_prefix("torqued serve: listening on ")
            .unwrap_or_else(|| panic!("{line:?}"))
    );
    let mut c = client::experiments(&ClientConfig::plaintext(url))
        .await
        .unwrap();
    let mut spec = paper_comparison("paper-sim", 0.1);
    spec.controllers.truncate(1);
    let x = c
        .submit(pb::SubmitExperimentRequest { spec: Some(spec) })
        .await
        .unwrap()
        .into_inner();
    until(&mut c, &x.id, |e| is(e, pb::ExperimentState::Succeeded)).await;
    // The server is strace's child: killing it ends strace too.
    let children =
        std::fs::read_to_string(format!("/proc/{0}/task/{0}/children", strace.id())).unwrap();
    let server: i32 = children.split_whitespace().next().unwrap().parse().unwrap();
    std::process::Command::new("kill")
        .args(["-KILL", &server.to_string()])
        .status()
        .unwrap();
    strace.wait().unwrap();

    // Each thread's system calls in order (strace splits a call another thread interrupted).
    let text = std::fs::read_to_string(&trace).unwrap();
    let mut calls: std::collections::HashMap<&str, Vec<String>> = Default::default();
    let mut pending: std::collections::HashMap<&str, String> = Default::default();
    for l in text.lines() {
        let Some((tid, rest)) = l.split_once(' ') else {
            continue;
        };
        let rest = rest.trim_start();
        if let Some(head) = rest.strip_suffix("<unfinished ...>") {
            pending.insert(tid, head.to_string());
        } else if rest.starts_with("<... ") {
            let tail = rest.split_once("resumed>").map_or("", |(_, t)| t);
            let head = pending.remove(tid).unwrap_or_default();
            calls.entry(tid).or_default().push(format!("{head}{tail}"));
        } else {
            calls.entry(tid).or_default().push(rest.to_string());
        }
    }
    let file = format!("{}-0.tqs\"", x.id);
    let (_, seq) = calls
        .iter()
        .find(|(_, seq)| {
            seq.iter()
                .any(|c| c.starts_with("rename") && c.contains(&file))
        })
        .unwrap_or_else(|| panic!("no rename of {file} in the trace:\n{text}"));
    let renamed = seq
        .iter()
        .position(|c| c.starts_with("rename") && c.contains(&file))
        .unwrap();
    let series_dir = format!("\"{}\"", data.join("series").display());
    let synced = seq[renamed..].iter().enumerate().any(|(k, c)| {
        let opened = c.starts_with("openat(") && c.contains(&series_dir);
        let fd = c.rsplit_once("= ").map(|(_, fd)| fd.trim().to_string());
        opened
            && fd.is_some_and(|fd| {
                seq[renamed + k..].iter().any(|s| {
                    s.starts_with(&format!("fsync({fd})")) || s.starts_with(&format!("fsync({fd} "))
                })
            })
    });
    assert!(
        synced,
        "after the rename, the series directory is opened and synced:\n{}",
        seq[renamed..].join("\n")
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

/// A tuning job killed mid-generation resumes from its stored candidates: none of them is lost or
/// scored again, the generation in flight is finished, and the job ends with what
/// `torqued::tune::run_local` finds with the same settings.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_sigkilled_tuning_job_resumes_from_its_candidates() {
    use torqued::control::ControllerKind;
    use torqued::experiment::plan::tuning_job;
    let dir = std::env::temp_dir().join(format!("torqued-tune-kill-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let data = dir.join("data");
    let (mut first, url) = serve(&data, &dir.join("serve1.log"));
    let mut c = client::experiments(&ClientConfig::plaintext(url))
        .await
        .unwrap();
    // Five generations of 11: the kill lands in the second or a later one.
    let spec = tuning_job(ControllerKind::DfontsmSta, "paper-sim", 55, 2, 5.0);
    let job = c
        .submit(pb::SubmitExperimentRequest {
            spec: Some(spec.clone()),
        })
        .await
        .unwrap()
        .into_inner();
    let running = until(&mut c, &job.id, |e| e.runs_done >= 12).await;
    assert!(is(&running, pb::ExperimentState::Running), "{running:?}");
    first.kill().unwrap();
    first.wait().unwrap();

    let before = {
        let (store, recovery) = SqliteStore::open(&data).unwrap();
        assert_eq!(recovery.requeued, std::slice::from_ref(&job.id));
        store.runs(&job.id).unwrap()
    };
    assert!(before.len() >= 12 && before.len() < 55, "{}", before.len());

    let (mut second, url) = serve(&data, &dir.join("serve2.log"));
    let mut c = client::experiments(&ClientConfig::plaintext(url))
        .await
        .unwrap();
    let done = until(&mut c, &job.id, |e| is(e, pb::ExperimentState::Succeeded)).await;
    assert_eq!((done.attempts, done.runs_done), (2, 55), "{done:?}");
    let r = crate::tuning::results(&mut c, &job.id).await;
    let expected = crate::tuning::local(&spec).await;
    crate::tuning::check_against_local(&r, &expected, 55);
    second.kill().unwrap();
    second.wait().unwrap();

    let (store, _) = SqliteStore::open(&data).unwrap();
    let after = store.runs(&job.id).unwrap();
    for run in &before {
        assert_eq!(Some(run), after.get(run.index as usize), "kept as it was");
    }
    // One claim per candidate, none taken over: nothing was scored twice.
    let claims = store.candidate_claims(&job.id).unwrap();
    assert_eq!(claims.len(), 55);
    assert!(
        claims.iter().all(|(_, _, takeovers)| *takeovers == 0),
        "{claims:?}"
    );
    drop(store);
    std::fs::remove_dir_all(&dir).unwrap();
}

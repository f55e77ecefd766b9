//! `torqued experiment …` and `torqued demo` as a user runs them: processes, a real server on
//! 127.0.0.1 with a temporary data directory.

use std::path::{Path, PathBuf};
use std::process::{Child, Output, Stdio};

use crate::common;
struct Server {
    child: Child,
    url: String,
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn serve(data: &Path) -> Server {
    let (child, url) = common::serve(
        &[
            "--log".as_ref(),
            "warn".as_ref(),
            "--data-dir".as_ref(),
            data.as_os_str(),
        ],
        Stdio::null(),
    );
    Server { child, url }
}

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("torqued-cli-exp-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn experiment(server: &Server, args: &[&str]) -> Output {
    let mut all = vec!["experiment", "--server", &server.url];
    all.extend_from_slice(args);
    common::torqued(&all)
}

fn text(b: &[u8]) -> String {
    String::from_utf8_lossy(b).into_owned()
}

#[test]
fn submit_watch_results_and_report_from_a_spec_file() {
    let dir = tmp("flow");
    let server = serve(&dir.join("data"));
    let example = std::fs::read_to_string(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/examples/experiment-paper.toml"
    ))
    .unwrap();
    let short = example.replace("duration_s = 10.0", "duration_s = 0.5");
    assert_ne!(short, example);
    let spec = dir.join("spec.toml");
    std::fs::write(&spec, short).unwrap();
    let out = experiment(&server, &["submit", spec.to_str().unwrap(), "--watch"]);
    assert!(out.status.success(), "{}", text(&out.stderr));
    let id = text(&out.stdout).trim().to_string();
    assert!(id.starts_with("exp-"), "{id}");
    // Not a terminal: one line per state and per 10 %.
    let progress = text(&out.stderr);
    assert!(
        progress.contains(&format!("{id} succeeded 100 % (3 of 3 runs done)")),
        "{progress}"
    );

    let out = experiment(&server, &["results", &id]);
    let table = text(&out.stdout);
    assert!(out.status.success(), "{}", text(&out.stderr));
    assert!(table.contains("Convergence time (s)"), "{table}");
    assert!(table.contains("DFONTSM-STA"), "{table}");
    assert!(table.contains("distance"), "{table}");

    let out = experiment(&server, &["results", &id, "--format", "json"]);
    let json: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(json["state"], "succeeded");
    assert_eq!(json["runs"].as_array().unwrap().len(), 3);
    assert_eq!(json["runs"][2]["controller"], "FONTSM");

    let out = experiment(&server, &["results", &id, "--format", "csv"]);
    let csv = text(&out.stdout);
    let mut lines = csv.lines();
    assert_eq!(
        lines.next(),
        Some("run,controller,repetition,metric,index,value")
    );
    // 3 runs × (6 per-joint metrics × 4 joints + 4 terminal values).
    assert_eq!(lines.count(), 3 * (6 * 4 + 4));

    let report = dir.join("report");
    let out = experiment(&server, &["report", &id, "--out", report.to_str().unwrap()]);
    assert!(out.status.success(), "{}", text(&out.stderr));
    for f in [
        "report.md",
        "results.json",
        "run-0.csv",
        "joint_tracking.png",
        "torques.png",
    ] {
        let len = std::fs::metadata(report.join(f))
            .map(|m| m.len())
            .unwrap_or(0);
        assert!(len > 100, "{f}: {len} bytes");
    }
    let md = std::fs::read_to_string(report.join("report.md")).unwrap();
    assert!(md.contains("| Joint 1 |"), "{md}");
    assert!(
        md.contains("![joint_tracking.png](joint_tracking.png)"),
        "{md}"
    );

    let out = experiment(&server, &["list"]);
    assert!(text(&out.stdout).contains(&id));
    // The server's address from a client config file instead of the flag.
    let client_toml = dir.join("client.toml");
    std::fs::write(&client_toml, format!("server = \"{}\"\n", server.url)).unwrap();
    let with_file = |path: &Path| {
        common::torqued(&[
            "experiment",
            "--client-config",
            path.to_str().unwrap(),
            "list",
        ])
    };
    let out = with_file(&client_toml);
    assert!(text(&out.stdout).contains(&id), "{}", text(&out.stderr));
    std::fs::write(&client_toml, "server = \"x\"\ncolour = 1\n").unwrap();
    let out = with_file(&client_toml);
    let want = format!("{}:2: unknown field `colour`", client_toml.display());
    assert!(text(&out.stderr).contains(&want), "{}", text(&out.stderr));
    let out = experiment(&server, &["show", &id]);
    assert!(
        text(&out.stdout).contains("state:      succeeded"),
        "{}",
        text(&out.stdout)
    );
    let out = experiment(&server, &["cancel", &id]);
    assert!(!out.status.success());
    assert!(
        text(&out.stderr).contains("is already succeeded"),
        "{}",
        text(&out.stderr)
    );
    drop(server);
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn a_bad_spec_file_names_its_line_and_is_not_submitted() {
    let dir = tmp("bad");
    let server = serve(&dir.join("data"));
    let spec = dir.join("bad.toml");
    std::fs::write(
        &spec,
        "name = \"x\"\ntarget = \"sim\"\ncase = \"paper-benchmark\"\n\n[[controllers]]\nkind = \"fontsm\"\ngains = \"quick\"\n",
    )
    .unwrap();
    let out = experiment(&server, &["submit", spec.to_str().unwrap()]);
    assert!(!out.status.success());
    let err = text(&out.stderr);
    assert!(
        err.contains(&format!(
            "{}:5: controllers[0].preset: unknown preset 'quick'",
            spec.display()
        )),
        "{err}"
    );
    let out = experiment(&server, &["list"]);
    assert_eq!(
        text(&out.stdout).lines().count(),
        1,
        "only the header: {}",
        text(&out.stdout)
    );
    drop(server);
    std::fs::remove_dir_all(&dir).unwrap();
}

/// `torqued demo` (through the edge agent) or `torqued demo --in-server`: the tables, the
/// report, and a line naming the path taken.
fn demo(extra: &[&str], names: &str) {
    let dir = tmp(&format!("demo{}", extra.len()));
    let out_dir = dir.join("report");
    let mut args = vec![
        "demo",
        "--duration-s",
        "0.5",
        "--out",
        out_dir.to_str().unwrap(),
    ];
    args.extend_from_slice(extra);
    let out = common::torqued(&args);
    assert!(out.status.success(), "{}", text(&out.stderr));
    let stdout = text(&out.stdout);
    assert!(
        stdout.starts_with("torqued demo: server on 127.0.0.1:"),
        "{stdout}"
    );
    for t in [
        "Convergence time (s)",
        "Chattering index",
        "Terminal RMSE (mm)",
        "succeeded",
        names,
    ] {
        assert!(stdout.contains(t), "{t}: {stdout}");
    }
    // Both gain sets, side by side with the paper's figures, and each set's own report.
    assert!(stdout.contains("Both gain sets side by side"), "{stdout}");
    assert!(
        stdout.contains("exp. gains      tuned paper fig."),
        "{stdout}"
    );
    assert!(stdout.contains("examples/tuned-gains.toml"), "{stdout}");
    assert!(out_dir.join("report.md").exists());
    for set in ["paper-experiment", "tuned"] {
        assert!(out_dir.join(set).join("report.md").exists(), "{set}");
        assert!(
            out_dir.join(set).join("terminal_path.png").exists(),
            "{set}"
        );
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn the_demo_runs_through_an_edge_agent_and_writes_the_report() {
    demo(
        &[],
        "paper comparison (paper-experiment gains) on 'sim-arm' via its edge agent",
    );
}

#[test]
fn the_demo_in_the_server_runs_the_simulator_with_hall_sensors() {
    demo(&["--in-server"], "paper-experiment gains, hall sensors");
}

#[test]
fn a_tuning_job_from_a_spec_file_gives_its_tuned_gains() {
    let dir = tmp("tune");
    let server = serve(&dir.join("data"));
    let example = std::fs::read_to_string(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/examples/experiment-tune.toml"
    ))
    .unwrap();
    let small = example
        .replace("duration_s = 10.0", "duration_s = 0.5")
        .replace("budget = 200", "budget = 22");
    assert_ne!(small, example);
    let spec = dir.join("tune.toml");
    std::fs::write(&spec, small).unwrap();
    let out = experiment(&server, &["submit", spec.to_str().unwrap(), "--watch"]);
    assert!(out.status.success(), "{}", text(&out.stderr));
    let id = text(&out.stdout).trim().to_string();
    let progress = text(&out.stderr);
    assert!(
        progress.contains(&format!("{id} succeeded 100 % (22 of 22 runs done)")),
        "{progress}"
    );
    let out = experiment(&server, &["results", &id]);
    let table = text(&out.stdout);
    assert!(table.contains("Tuned gains"), "{table}");
    assert!(table.contains("best objective"), "{table}");
    let out = experiment(&server, &["results", &id, "--format", "json"]);
    let json: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(json["runs"].as_array().unwrap().len(), 22);
    let joints = json["tuned"]["gains"]["dfontsm_sta"]["joints"]
        .as_array()
        .unwrap();
    assert_eq!(joints.len(), 4);
    let best = json["tuned"]["run_index"].as_u64().unwrap() as usize;
    assert!(
        json["runs"][best]["objective"].as_f64().unwrap()
            <= json["runs"][0]["objective"].as_f64().unwrap()
    );
    // No series per candidate: the report says what to do instead.
    let out = experiment(
        &server,
        &["report", &id, "--out", dir.join("r").to_str().unwrap()],
    );
    assert!(!out.status.success());
    assert!(
        text(&out.stderr).contains("is a tuning job, which keeps no series"),
        "{}",
        text(&out.stderr)
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn tune_with_a_target_runs_on_the_servers_queue_and_gives_what_tuning_here_gives() {
    let dir = tmp("tune-target");
    let server = serve(&dir.join("data"));
    let args = [
        "tune",
        "--controller",
        "fontsm_sta",
        "--budget",
        "22",
        "--duration",
        "0.5",
        "--seed",
        "3",
        "--json",
    ];
    let here = common::torqued(&args);
    assert!(here.status.success(), "{}", text(&here.stderr));
    let mut queued: Vec<&str> = args.to_vec();
    queued.extend(["--target", &server.url]);
    let there = common::torqued(&queued);
    assert!(there.status.success(), "{}", text(&there.stderr));
    assert!(
        text(&there.stderr).contains("succeeded 100 % (22 of 22 runs done)"),
        "{}",
        text(&there.stderr)
    );
    let (here, there): (serde_json::Value, serde_json::Value) = (
        serde_json::from_slice(&here.stdout).unwrap(),
        serde_json::from_slice(&there.stdout).unwrap(),
    );
    for key in [
        "gains",
        "objective",
        "terminal_rmse_mm",
        "chattering_nm",
        "runs",
        "best_index",
        "settings",
    ] {
        assert_eq!(here[key], there[key], "{key}");
    }
    // What the queue cannot express is refused before anything is sent.
    let mut delayed = queued.clone();
    delayed.extend(["--delay-periods", "1"]);
    let out = common::torqued(&delayed);
    assert!(!out.status.success());
    assert!(
        text(&out.stderr).contains("--delay-periods"),
        "{}",
        text(&out.stderr)
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

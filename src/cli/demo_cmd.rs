//! `torqued demo`: the whole service in one command, with nothing to set up. A server on an
//! ephemeral loopback port with a temporary experiment store and an edge agent on the `sim`
//! transport (simulated EPOS4 drives with hall-sensor resolution, in lockstep) registered as arm
//! `sim-arm`; the paper's comparison (three controllers, `paper-benchmark`) submitted through the
//! gRPC API for that arm, its progress, the three tables, and the report written to a directory.
//! `--in-server`: the server's own simulator instead (hall sensor model; the figures of
//! `torqued reproduce`).

use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::Arc;

use anyhow::{Context, Result};
use torqued::client::{self, ClientConfig};
use torqued::edge::config::EdgeConfig;
use torqued::experiment::plan::paper_comparison;
use torqued::experiment::scheduler::default_workers;
use torqued::server::experiments::{ExperimentOptions, Storage};
use torqued::server::{self, ServeOptions};

use super::{experiment_cmd, tune_cmd};
use torqued::reproduce::paper_figures;
use torqued::wire::convert;
use torqued::wire::proto::v1 as pb;

#[derive(clap::Args, Debug)]
pub struct DemoArgs {
    /// Simulated time per run, s (the paper's benchmark is 10 s).
    #[arg(long, default_value_t = 10.0)]
    duration_s: f64,
    /// The gain preset: paper-experiment (Tables 10–11, tuned on the hall-sensor arm) or
    /// paper-sim (Tables 5–6, which go unstable with hall sensors on this model: see the README).
    #[arg(long, default_value = "paper-experiment", value_parser = ["paper-experiment", "paper-sim"])]
    gains: String,
    /// The tuned gains to compare with (default: the committed examples/tuned-gains.toml).
    #[arg(long, value_name = "FILE")]
    tuned_file: Option<PathBuf>,
    /// Where the report goes.
    #[arg(long, value_name = "DIR", default_value = "torqued-demo")]
    out: PathBuf,
    /// Keep the temporary experiment store (its path is printed) instead of deleting it.
    #[arg(long)]
    keep_store: bool,
    /// Run in the server's own simulator (target "sim", hall sensor model: the figures of
    /// `torqued reproduce`) instead of through the edge agent on simulated drives.
    #[arg(long)]
    in_server: bool,
}

/// The example sim agent, pointed at `url`, deterministic (lockstep) and armed once ready (an
/// operator's arm is implied by asking for the demo), with a wider velocity limit.
fn demo_agent(url: &str) -> Result<EdgeConfig> {
    let mut text = include_str!("../../examples/edge-sim.toml").to_string();
    for (from, to) in [
        (
            "url = \"http://127.0.0.1:50051\"",
            format!("url = \"{url}\""),
        ),
        ("lockstep = false", "lockstep = true".into()),
        ("arm_on_start = false", "arm_on_start = true".into()),
        // FONTSM's first transient takes joint 2 past the example's 4 rad/s, which stops the
        // arm (as it should stop a real one): the demo's simulated arm is allowed 10 rad/s.
        (
            "velocity_limit_rad_s = 4.0",
            "velocity_limit_rad_s = 10.0".into(),
        ),
        (
            "control_listen = \"127.0.0.1:9310\"",
            "control_listen = \"127.0.0.1:0\"".into(),
        ),
    ] {
        anyhow::ensure!(
            text.contains(from),
            "examples/edge-sim.toml has no `{from}`"
        );
        text = text.replace(from, &to);
    }
    Ok(EdgeConfig::parse(&text, "examples/edge-sim.toml (demo)")?)
}

pub fn run(a: &DemoArgs) -> Result<()> {
    let data_dir = std::env::temp_dir().join(format!("torqued-demo-{}", std::process::id()));
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .context("starting the async runtime")?;
    let result = rt.block_on(demo(a, &data_dir));
    if a.keep_store {
        println!("experiment store kept in {}", data_dir.display());
    } else {
        let _ = std::fs::remove_dir_all(&data_dir);
    }
    result
}

async fn demo(a: &DemoArgs, data_dir: &std::path::Path) -> Result<()> {
    let (listener, addr) = server::bind(SocketAddr::from(([127, 0, 0, 1], 0)))
        .await
        .context("binding 127.0.0.1:0")?;
    let options = ServeOptions {
        experiments: Some(ExperimentOptions {
            storage: Storage::Sqlite {
                data_dir: data_dir.to_path_buf(),
            },
            workers: default_workers(),
            admins: Vec::new(),
            arm_run_margin: torqued::experiment::arm_worker::DEFAULT_RUN_MARGIN,
            arms: torqued::server::arms::ArmAccess::open(),
            limits: Default::default(),
        }),
        metrics: Arc::default(),
        ..ServeOptions::default()
    };
    let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
    let server = tokio::spawn(server::serve_on(listener, options, async {
        let _ = stopped.await;
    }));
    println!(
        "torqued demo: server on {addr} (experiment store {})",
        data_dir.display()
    );
    let url = format!("http://{addr}");
    let cfg = ClientConfig::plaintext(url.clone());
    let (agent_stop, agent_stopped) = tokio::sync::oneshot::channel::<()>();
    let agent = if !a.in_server {
        let edge = demo_agent(&url)?;
        let arm = edge
            .experiments
            .as_ref()
            .map(|x| x.arm.clone())
            .unwrap_or_default();
        let (ready_tx, ready_rx) = tokio::sync::oneshot::channel();
        let task = tokio::spawn(torqued::edge::run(
            edge,
            async {
                let _ = agent_stopped.await;
            },
            move |_| {
                let _ = ready_tx.send(());
            },
        ));
        if ready_rx.await.is_err() {
            let e = task.await.context("the demo agent task")?;
            return Err(e
                .err()
                .map_or_else(|| anyhow::anyhow!("the demo agent ended"), Into::into));
        }
        println!("edge agent on simulated EPOS4 drives, arm '{arm}' (lockstep, armed)");
        Some((task, arm))
    } else {
        None
    };
    let outcome = async {
        let mut c = client::experiments(&cfg).await?;
        let tuned = tune_cmd::load_gains_file(a.tuned_file.as_deref())?;
        let paper = paper_comparison(&a.gains, a.duration_s);
        let mut with_tuned = paper.clone();
        with_tuned.controllers = tuned.gains.iter().map(convert::gains_to_proto).collect();
        let sets = [
            (format!("{} gains", a.gains), a.gains.clone(), paper),
            ("tuned gains".to_string(), "tuned".to_string(), with_tuned),
        ];
        let mut done = Vec::new();
        for (label, dir, mut spec) in sets {
            spec.name = format!("paper comparison ({label}, hall sensors)");
            if let Some((_, arm)) = &agent {
                // The drives' encoders are the arm's sensors (48 increments per motor turn: hall).
                spec.target.clone_from(arm);
                spec.sim = None;
                spec.name = format!("paper comparison ({label}) on '{arm}' via its edge agent");
            }
            let e = experiment_cmd::submit(&mut c, spec).await?;
            println!(
                "submitted {} \"{}\": {} runs of {} s (DFONTSM-STA, FONTSM-STA, FONTSM on paper-benchmark)",
                e.id,
                e.spec.as_ref().map_or("", |s| s.name.as_str()),
                e.runs_total,
                a.duration_s
            );
            let end = experiment_cmd::watch(&mut c, &e.id).await?;
            if experiment_cmd::state_name(end.state) != "succeeded" {
                anyhow::bail!("{}: {} {}", end.id, experiment_cmd::state_name(end.state), end.reason);
            }
            let r = experiment_cmd::results(&mut c, &e.id).await?;
            println!();
            print!("{}", experiment_cmd::results_text(&r));
            let sub = a.out.join(&dir);
            let written = experiment_cmd::report(&mut c, &e.id, &sub).await?;
            println!("report: {} ({} files)\n", sub.display(), written.len());
            done.push((label, dir, r));
        }
        let ((a_label, a_dir, ra), (b_label, b_dir, rb)) = (&done[0], &done[1]);
        let text = side_by_side(ra, rb, a_label, b_label);
        println!("== Both gain sets side by side, with the paper's Tables 12–14 (its hall-sensor experiment) ==\n");
        print!("{text}");
        let s = &tuned.setup;
        let how = format!(
            "The tuned gains: `torqued tune --controller all` on case {}, model {}, sensor {}, delay {} \
             periods, {} s runs, budget {} runs per controller, seed {}, from the {} gains; objective: terminal \
             RMSE distance (mm) + {} × mean chattering index (N·m) + 1000 × torque-limit excess \
             ({}; `torqued reproduce --gains tuned` re-runs them).",
            s.case,
            s.model,
            s.sensor,
            s.delay_periods,
            s.duration_s,
            s.settings.budget_runs,
            s.settings.seed,
            s.start,
            s.objective.chattering_weight_mm_per_nm,
            a.tuned_file
                .as_ref()
                .map_or(tune_cmd::COMMITTED_PATH.to_string(), |p| p.display().to_string()),
        );
        println!("{how}");
        std::fs::create_dir_all(&a.out).with_context(|| format!("--out {}", a.out.display()))?;
        let md = a.out.join("report.md");
        std::fs::write(
            &md,
            format!(
                "# torqued demo: the paper's comparison with two gain sets\n\n{how}\n\n\
                 Each set's own report, with its settings and figures: [{a_label}]({a_dir}/report.md), \
                 [{b_label}]({b_dir}/report.md).\n\n```\n{text}```\n"
            ),
        )
        .with_context(|| format!("writing {}", md.display()))?;
        println!("report: {} (open report.md)", md.display());
        Ok::<_, anyhow::Error>(())
    }
    .await;
    if let Some((task, _)) = agent {
        let _ = agent_stop.send(());
        match task.await {
            Ok(Ok(())) => {}
            Ok(Err(e)) => return Err(e).context("the demo agent"),
            Err(e) => return Err(e).context("the demo agent task"),
        }
    }
    let _ = stop.send(());
    match server.await {
        Ok(Ok(())) => {}
        Ok(Err(e)) => return Err(e).context("the demo server"),
        Err(e) => return Err(e).context("the demo server task"),
    }
    outcome
}

/// The three tables of two experiments side by side: per controller, the first set, the second
/// set and the paper's Tables 12–14 figure (its experiment, hall sensors).
fn side_by_side(
    a: &pb::ExperimentResults,
    b: &pb::ExperimentResults,
    a_label: &str,
    b_label: &str,
) -> String {
    use std::fmt::Write as _;
    use torqued::control::ControllerKind;
    let mut out = String::new();
    // Eleven characters a column: "paper-experiment gains" → "exp. gains".
    let short = |l: &str| match l.split_whitespace().next().unwrap_or(l) {
        "paper-experiment" => "exp. gains".to_string(),
        "paper-sim" => "sim gains".to_string(),
        other => other.chars().take(10).collect(),
    };
    let (sa, sb) = (short(a_label), short(b_label));
    let _ = write!(out, "{:<10}", "");
    for k in ControllerKind::ALL {
        let _ = write!(out, "{:^33}", k.label());
    }
    out.push('\n');
    let _ = write!(out, "{:<10}", "");
    for _ in ControllerKind::ALL {
        let _ = write!(out, "{sa:>11}{sb:>11}{:>11}", "paper fig.");
    }
    out.push('\n');
    for (t, (ta, tb)) in a.tables.iter().zip(&b.tables).enumerate() {
        let _ = writeln!(out, "{}", ta.title);
        for (i, (ra, rb)) in ta.rows.iter().zip(&tb.rows).enumerate() {
            let _ = write!(out, "{:<10}", ra.name);
            for (c, k) in ControllerKind::ALL.into_iter().enumerate() {
                let p = paper_figures(k, "paper-experiment").and_then(|p| match t {
                    0 => p.convergence_s.get(i).copied(),
                    1 => p.chattering_nm.get(i).copied(),
                    _ => p.terminal_rmse_mm.get(i).copied(),
                });
                let cell = |r: &pb::TableRow| r.cells.get(c).cloned().unwrap_or_default();
                let _ = write!(
                    out,
                    "{:>11}{:>11}{:>11}",
                    cell(ra),
                    cell(rb),
                    p.map_or("-".into(), |v| format!("{v}"))
                );
            }
            out.push('\n');
        }
        out.push('\n');
    }
    out
}

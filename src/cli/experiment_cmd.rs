//! `torqued experiment …`: submit a spec file, watch it, list, show, cancel, print the results
//! and write a report, all through `torqued.v1.ExperimentService`.

use std::io::{IsTerminal, Write as _};
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use serde_json::json;
use torqued::client::{self, ClientConfig, ClientTls, ExperimentClient};
use torqued::control::ControllerKind;
use torqued::experiment::{self, series, spec_file};
use torqued::reproduce::Run;
use torqued::wire::proto::v1 as pb;

use super::plots;

/// Where the server is and who we are: flags, then the environment, then the client config
/// file, then the default (the local server, no token).
#[derive(clap::Args, Debug, Clone)]
pub struct ServerArgs {
    /// The server, http://HOST:PORT or https://HOST:PORT [default: http://127.0.0.1:50051].
    #[arg(long, global = true, env = "TORQUED_URL")]
    server: Option<String>,
    /// A client config file (TOML keys: server, token, ca, domain) [default:
    /// ~/.config/torqued/client.toml when it exists].
    #[arg(long, global = true, env = "TORQUED_CLIENT_CONFIG")]
    client_config: Option<PathBuf>,
    /// Bearer token (from the server's [[tokens]]); visible in `ps`: prefer --token-file or
    /// the environment.
    #[arg(long, global = true, env = "TORQUED_TOKEN", hide_env_values = true)]
    token: Option<String>,
    /// A file whose first line is the bearer token.
    #[arg(
        long,
        global = true,
        env = "TORQUED_TOKEN_FILE",
        conflicts_with = "token"
    )]
    token_file: Option<PathBuf>,
    /// https: the CA that signed the server's certificate (PEM).
    #[arg(long, global = true, env = "TORQUED_CA")]
    ca: Option<PathBuf>,
    /// https: the name in the server's certificate (default: the url's host).
    #[arg(long, global = true)]
    domain: Option<String>,
}

#[derive(clap::Args, Debug)]
pub struct ExperimentArgs {
    #[command(flatten)]
    server: ServerArgs,
    #[command(subcommand)]
    command: ExperimentCommand,
}

#[derive(clap::Subcommand, Debug)]
enum ExperimentCommand {
    /// Submit a spec file (TOML, see examples/experiment-paper.toml); prints the id.
    Submit {
        /// The spec file (TOML).
        spec: PathBuf,
        /// Follow it to the end with a progress bar; exit status 1 unless it succeeds.
        #[arg(long)]
        watch: bool,
    },
    /// Experiments, newest first.
    List {
        /// queued, running, succeeded, failed or cancelled.
        #[arg(long)]
        state: Option<String>,
        #[arg(long)]
        target: Option<String>,
        /// Another principal's (admins only).
        #[arg(long)]
        owner: Option<String>,
        /// At most this many.
        #[arg(long, default_value_t = 50)]
        limit: u32,
    },
    /// One experiment's state and spec.
    Show {
        /// The experiment's id (exp-…).
        id: String,
    },
    /// Follow an experiment to the end.
    Watch {
        /// The experiment's id (exp-…).
        id: String,
    },
    /// Cancel a queued or running experiment.
    Cancel {
        /// The experiment's id (exp-…).
        id: String,
    },
    /// The metrics of every run and the paper's tables.
    Results {
        id: String,
        #[arg(long, default_value = "table", value_parser = ["table", "json", "csv"])]
        format: String,
    },
    /// Write the plots (PNG), the series (CSV) and a Markdown report into DIR.
    Report {
        id: String,
        #[arg(long, value_name = "DIR")]
        out: PathBuf,
    },
}

/// The client config file.
#[derive(Debug, Default, serde::Deserialize)]
#[serde(deny_unknown_fields)]
struct ClientFile {
    server: Option<String>,
    token: Option<String>,
    /// Relative to the file's directory.
    ca: Option<PathBuf>,
    domain: Option<String>,
}

fn client_file(explicit: Option<&Path>) -> Result<Option<(PathBuf, ClientFile)>> {
    let path = match explicit {
        Some(p) => p.to_path_buf(),
        None => {
            let base = std::env::var_os("XDG_CONFIG_HOME")
                .map(PathBuf::from)
                .or_else(|| std::env::var_os("HOME").map(|h| PathBuf::from(h).join(".config")));
            match base.map(|b| b.join("torqued").join("client.toml")) {
                Some(p) if p.exists() => p,
                _ => return Ok(None),
            }
        }
    };
    let text = std::fs::read_to_string(&path)
        .with_context(|| format!("client config {}: cannot read", path.display()))?;
    let file: ClientFile = toml::from_str(&text).map_err(|e| {
        let line = e.span().map_or(1, |s| {
            text[..s.start.min(text.len())].matches('\n').count() + 1
        });
        anyhow::anyhow!("{}:{line}: {}", path.display(), e.message())
    })?;
    Ok(Some((path, file)))
}

impl ServerArgs {
    /// The server at `url`, the rest as the flags' defaults would find it (the environment,
    /// then the client config file).
    pub fn for_url(url: &str) -> Self {
        let env = |k: &str| std::env::var_os(k).filter(|v| !v.is_empty());
        Self {
            server: Some(url.to_string()),
            client_config: env("TORQUED_CLIENT_CONFIG").map(PathBuf::from),
            token: env("TORQUED_TOKEN").and_then(|v| v.into_string().ok()),
            token_file: env("TORQUED_TOKEN_FILE").map(PathBuf::from),
            ca: env("TORQUED_CA").map(PathBuf::from),
            domain: None,
        }
    }

    pub fn config(&self) -> Result<ClientConfig> {
        let (path, file) = client_file(self.client_config.as_deref())?.unzip();
        let file = file.unwrap_or_default();
        let server = self
            .server
            .clone()
            .or(file.server)
            .unwrap_or_else(|| "http://127.0.0.1:50051".to_string());
        let mut cfg = ClientConfig::plaintext(server.clone());
        let from_token_file = self
            .token_file
            .as_deref()
            .map(super::read_token_file)
            .transpose()?;
        if let Some(t) = self.token.clone().or(from_token_file).or(file.token) {
            cfg = cfg.with_token(t);
        }
        let from_file = file
            .ca
            .map(|ca| match path.as_deref().and_then(Path::parent) {
                Some(dir) if ca.is_relative() => dir.join(ca),
                _ => ca,
            });
        if let Some(ca) = self.ca.clone().or(from_file) {
            let domain = self.domain.clone().or(file.domain);
            let tls = ClientTls::from_ca_file(&ca, domain, &server)
                .with_context(|| format!("ca {}", ca.display()))?;
            cfg = cfg.with_tls(tls);
        }
        Ok(cfg)
    }
}

pub fn run(a: &ExperimentArgs) -> Result<()> {
    let cfg = a.server.config()?;
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .context("starting the async runtime")?;
    rt.block_on(async {
        let mut c = client::experiments(&cfg)
            .await
            .with_context(|| format!("--server {}", cfg.url))?;
        match &a.command {
            ExperimentCommand::Submit { spec, watch: w } => {
                let s = spec_file::load(spec)?;
                let e = submit(&mut c, s).await?;
                println!("{}", e.id);
                if *w {
                    let end = watch(&mut c, &e.id).await?;
                    finished_ok(&end)?;
                }
                Ok(())
            }
            ExperimentCommand::List {
                state,
                target,
                owner,
                limit,
            } => list(&mut c, state.as_deref(), target, owner, *limit).await,
            ExperimentCommand::Show { id } => {
                let e = c
                    .get(pb::GetExperimentRequest {
                        experiment_id: id.clone(),
                    })
                    .await
                    .context("get")?
                    .into_inner();
                show(&e);
                Ok(())
            }
            ExperimentCommand::Watch { id } => {
                let end = watch(&mut c, id).await?;
                finished_ok(&end)
            }
            ExperimentCommand::Cancel { id } => {
                let e = c
                    .cancel(pb::CancelExperimentRequest {
                        experiment_id: id.clone(),
                    })
                    .await
                    .context("cancel")?
                    .into_inner();
                println!("{}: {}", e.id, state_name(e.state));
                Ok(())
            }
            ExperimentCommand::Results { id, format } => {
                let r = results(&mut c, id).await?;
                match format.as_str() {
                    "json" => println!("{}", serde_json::to_string_pretty(&results_json(&r))?),
                    "csv" => print!("{}", results_csv(&r)),
                    _ => print!("{}", results_text(&r)),
                }
                Ok(())
            }
            ExperimentCommand::Report { id, out } => {
                let written = report(&mut c, id, out).await?;
                for p in written {
                    println!("wrote {}", p.display());
                }
                Ok(())
            }
        }
    })
}

pub async fn submit(c: &mut ExperimentClient, spec: pb::ExperimentSpec) -> Result<pb::Experiment> {
    Ok(c.submit(pb::SubmitExperimentRequest { spec: Some(spec) })
        .await
        .context("submit")?
        .into_inner())
}

fn finished_ok(e: &pb::Experiment) -> Result<()> {
    if e.state != pb::ExperimentState::Succeeded as i32 {
        bail!("{}: {} {}", e.id, state_name(e.state), e.reason);
    }
    Ok(())
}

pub fn state_name(s: i32) -> &'static str {
    match pb::ExperimentState::try_from(s) {
        Ok(pb::ExperimentState::Queued) => "queued",
        Ok(pb::ExperimentState::Running) => "running",
        Ok(pb::ExperimentState::Succeeded) => "succeeded",
        Ok(pb::ExperimentState::Failed) => "failed",
        Ok(pb::ExperimentState::Cancelled) => "cancelled",
        _ => "unknown",
    }
}

fn is_final(s: i32) -> bool {
    matches!(state_name(s), "succeeded" | "failed" | "cancelled")
}

/// Follows the experiment to its end, with a progress bar on a terminal (stderr) and one line per
/// change of state (or per 10 %) otherwise.
pub async fn watch(c: &mut ExperimentClient, id: &str) -> Result<pb::Experiment> {
    let mut stream = c
        .watch(pb::WatchExperimentRequest {
            experiment_id: id.to_string(),
        })
        .await
        .context("watch")?
        .into_inner();
    let tty = std::io::stderr().is_terminal();
    let mut last: Option<pb::Experiment> = None;
    let mut shown = (String::new(), -1i64);
    while let Some(e) = stream.message().await.context("watch")? {
        let state = state_name(e.state);
        let step = (e.progress_percent / 10.0).floor() as i64;
        if tty {
            let filled = (e.progress_percent / 5.0).round() as usize;
            eprint!(
                "\r{} [{}{}] {:5.1} % {state:<9} run {}/{}",
                e.id,
                "#".repeat(filled.min(20)),
                ".".repeat(20 - filled.min(20)),
                e.progress_percent,
                (e.runs_done + u32::from(state == "running")).min(e.runs_total),
                e.runs_total
            );
            let _ = std::io::stderr().flush();
        } else if shown != (state.to_string(), step) {
            eprintln!(
                "{} {state} {:.0} % ({} of {} runs done)",
                e.id, e.progress_percent, e.runs_done, e.runs_total
            );
        }
        shown = (state.to_string(), step);
        let end = is_final(e.state);
        last = Some(e);
        if end {
            break;
        }
    }
    if tty {
        eprintln!();
    }
    let e = last.context("watch: the server sent nothing")?;
    if !is_final(e.state) {
        bail!(
            "watch: the stream ended while {} was {}",
            e.id,
            state_name(e.state)
        );
    }
    if !e.reason.is_empty() {
        eprintln!("{}: {}", e.id, e.reason);
    }
    Ok(e)
}

async fn list(
    c: &mut ExperimentClient,
    state: Option<&str>,
    target: &Option<String>,
    owner: &Option<String>,
    limit: u32,
) -> Result<()> {
    let state = match state {
        None => pb::ExperimentState::Unspecified,
        Some(s) => pb::ExperimentState::from_str_name(&format!(
            "EXPERIMENT_STATE_{}",
            s.to_ascii_uppercase()
        ))
        .with_context(|| {
            format!("--state: unknown state '{s}' (queued, running, succeeded, failed, cancelled)")
        })?,
    };
    let mut token = String::new();
    let mut rows = Vec::new();
    loop {
        let page = c
            .list(pb::ListExperimentsRequest {
                state: state as i32,
                target: target.clone().unwrap_or_default(),
                owner: owner.clone().unwrap_or_default(),
                page_size: limit.clamp(1, 500),
                page_token: token,
            })
            .await
            .context("list")?
            .into_inner();
        rows.extend(page.experiments);
        token = page.next_page_token;
        if token.is_empty() || rows.len() >= limit as usize {
            break;
        }
    }
    rows.truncate(limit as usize);
    println!(
        "{:<22} {:<10} {:>6} {:<10} {:<12} NAME",
        "ID", "STATE", "%", "TARGET", "OWNER"
    );
    for e in &rows {
        let spec = e.spec.clone().unwrap_or_default();
        println!(
            "{:<22} {:<10} {:>6.1} {:<10} {:<12} {}",
            e.id,
            state_name(e.state),
            e.progress_percent,
            spec.target,
            e.owner,
            spec.name
        );
    }
    Ok(())
}

fn show(e: &pb::Experiment) {
    let spec = e.spec.clone().unwrap_or_default();
    println!("id:         {}", e.id);
    println!("name:       {}", spec.name);
    println!("owner:      {}", e.owner);
    println!("target:     {}", spec.target);
    println!("state:      {}", state_name(e.state));
    if !e.reason.is_empty() {
        println!("reason:     {}", e.reason);
    }
    println!(
        "progress:   {:.1} % ({} of {} runs)",
        e.progress_percent, e.runs_done, e.runs_total
    );
    println!("priority:   {}", spec.priority);
    println!("attempts:   {}", e.attempts);
    println!("submitted:  {} ms since the epoch", e.submitted_unix_ms);
    if spec.not_before_unix_ms > 0 {
        println!("not before: {} ms since the epoch", spec.not_before_unix_ms);
    }
    let labels = experiment::column_labels(&spec);
    println!("controllers: {}", labels.join(", "));
}

pub async fn results(c: &mut ExperimentClient, id: &str) -> Result<pb::ExperimentResults> {
    Ok(c.results(pb::ResultsRequest {
        experiment_id: id.to_string(),
    })
    .await
    .context("results")?
    .into_inner())
}

/// The tables as text, then one line per run with warnings.
pub fn results_text(r: &pb::ExperimentResults) -> String {
    let mut out = String::new();
    let e = r.experiment.clone().unwrap_or_default();
    let spec = e.spec.clone().unwrap_or_default();
    out.push_str(&format!(
        "{} — {} ({}, {} of {} runs)\n\n",
        e.id,
        spec.name,
        state_name(e.state),
        r.runs.len(),
        e.runs_total
    ));
    for t in &r.tables {
        out.push_str(&experiment::render_table(t));
        out.push('\n');
    }
    if spec.tune.is_some() {
        // A tuning job: one line per candidate whose run failed.
        for run in r.runs.iter().filter(|r| !r.failure.is_empty()) {
            out.push_str(&format!(
                "candidate {}: failed: {}\n",
                run.index, run.failure
            ));
        }
        return out;
    }
    let labels = experiment::column_labels(&spec);
    // Repetitions share their controller's warnings: once per controller.
    for run in r.runs.iter().filter(|r| r.repetition == 0) {
        for w in &run.warnings {
            let label = labels
                .get(run.controller as usize)
                .map_or("?", String::as_str);
            out.push_str(&format!("run {} ({label}): warning: {w}\n", run.index));
        }
    }
    out
}

fn results_json(r: &pb::ExperimentResults) -> serde_json::Value {
    let e = r.experiment.clone().unwrap_or_default();
    let labels = experiment::column_labels(&e.spec.clone().unwrap_or_default());
    let runs: Vec<_> = r
        .runs
        .iter()
        .map(|run| {
            let m = experiment::metrics_of(&run.metrics.clone().unwrap_or_default());
            let mut v = json!({
                "index": run.index,
                "controller": labels.get(run.controller as usize),
                "repetition": run.repetition,
                "metrics": run.metrics.as_ref().map(|_| m),
                "warnings": run.warnings,
            });
            if !run.candidate.is_empty() {
                v["objective"] = json!(run.objective);
                v["candidate"] = json!(run.candidate);
                v["failure"] = json!((!run.failure.is_empty()).then_some(&run.failure));
            }
            v
        })
        .collect();
    // A tuning job's best candidate, its gains in the proto's gain message shape.
    let tuned = r.tuned.as_ref().and_then(|t| {
        let gains = torqued::wire::convert::gains(t.controller.as_ref()?).ok()?;
        Some(json!({
            "gains": super::tune_cmd::gains_json(&gains),
            "objective": t.objective,
            "run_index": t.run_index,
        }))
    });
    let tables: Vec<_> = r
        .tables
        .iter()
        .map(|t| {
            json!({
                "title": t.title,
                "columns": t.columns,
                "rows": t.rows.iter().map(|row| json!({"name": row.name, "cells": row.cells})).collect::<Vec<_>>(),
            })
        })
        .collect();
    json!({
        "id": e.id,
        "state": state_name(e.state),
        "reason": e.reason,
        "runs": runs,
        "tables": tables,
        "tuned": tuned,
    })
}

/// Long format: one value per line (run, controller, repetition, metric, joint or axis, value).
fn results_csv(r: &pb::ExperimentResults) -> String {
    let e = r.experiment.clone().unwrap_or_default();
    let labels = experiment::column_labels(&e.spec.clone().unwrap_or_default());
    let mut out = String::from("run,controller,repetition,metric,index,value\n");
    for run in &r.runs {
        let m = run.metrics.clone().unwrap_or_default();
        let label = labels
            .get(run.controller as usize)
            .map_or("?", String::as_str);
        let metrics: [(&str, &Vec<f64>); 7] = [
            ("convergence_s", &m.convergence_s),
            ("chattering_nm", &m.chattering_nm),
            ("chattering_after_1s_nm", &m.chattering_after_1s_nm),
            ("joint_rmse_deg", &m.joint_rmse_deg),
            ("terminal_rmse_mm", &m.terminal_rmse_mm),
            ("max_abs_torque_nm", &m.max_abs_torque_nm),
            (
                "torque_squared_integral_nm2_s",
                &m.torque_squared_integral_nm2_s,
            ),
        ];
        for (name, values) in metrics {
            for (i, v) in values.iter().enumerate() {
                out.push_str(&format!(
                    "{},{label},{},{name},{i},{v}\n",
                    run.index, run.repetition
                ));
            }
        }
    }
    out
}

/// Downloads one run's series (CSV).
pub async fn series_csv(c: &mut ExperimentClient, id: &str, run_index: u32) -> Result<String> {
    let mut s = c
        .series(pb::SeriesRequest {
            experiment_id: id.to_string(),
            run_index,
        })
        .await
        .with_context(|| format!("series of run {run_index}"))?
        .into_inner();
    let mut bytes = Vec::new();
    while let Some(chunk) = s.message().await.context("series")? {
        bytes.extend_from_slice(&chunk.data);
    }
    String::from_utf8(bytes).context("series: not UTF-8")
}

/// Writes `report.md`, `results.json`, one CSV per run and the PNG plots (the first repetition of
/// each controller) into `dir`.
pub async fn report(c: &mut ExperimentClient, id: &str, dir: &Path) -> Result<Vec<PathBuf>> {
    let r = results(c, id).await?;
    if r.runs.is_empty() {
        bail!("{id}: no finished runs to report yet");
    }
    if r.tuned.is_some() || r.runs.iter().any(|run| !run.candidate.is_empty()) {
        bail!("{id} is a tuning job, which keeps no series: `torqued experiment results {id} --format json` gives its candidates and tuned gains (run them in a comparison for a report)");
    }
    std::fs::create_dir_all(dir).with_context(|| format!("--out {}", dir.display()))?;
    let mut written = Vec::new();
    let mut runs = Vec::new();
    for run in &r.runs {
        let csv = series_csv(c, id, run.index).await?;
        let path = dir.join(format!("run-{}.csv", run.index));
        std::fs::write(&path, &csv).with_context(|| format!("writing {}", path.display()))?;
        written.push(path);
        if run.repetition == 0 {
            let recording = series::read_csv(&csv).with_context(|| format!("run {}", run.index))?;
            let kind = match pb::ControllerKind::try_from(run.kind) {
                Ok(pb::ControllerKind::Fontsm) => ControllerKind::Fontsm,
                Ok(pb::ControllerKind::FontsmSta) => ControllerKind::FontsmSta,
                _ => ControllerKind::DfontsmSta,
            };
            runs.push(Run {
                kind,
                warnings: run.warnings.clone(),
                metrics: experiment::metrics_of(&run.metrics.clone().unwrap_or_default()),
                recording,
            });
        }
    }
    let figures = plots::write_all(dir, &runs)?;
    let json_path = dir.join("results.json");
    std::fs::write(&json_path, serde_json::to_string_pretty(&results_json(&r))?)
        .with_context(|| format!("writing {}", json_path.display()))?;
    written.push(json_path);
    let md = dir.join("report.md");
    let mut text = String::new();
    let e = r.experiment.clone().unwrap_or_default();
    let spec = e.spec.clone().unwrap_or_default();
    text.push_str(&format!("# {}\n\n", spec.name));
    text.push_str(&format!(
        "Experiment `{}` on `{}`, {} ({} runs). Generated by `torqued experiment report {}`.\n\n",
        e.id,
        spec.target,
        state_name(e.state),
        r.runs.len(),
        e.id
    ));
    text.push_str(&settings_md(&spec, &r.server_version));
    for t in &r.tables {
        text.push_str(&format!("## {}\n\n| |", t.title));
        for col in &t.columns {
            text.push_str(&format!(" {col} |"));
        }
        text.push_str("\n|---|");
        text.push_str(&"---:|".repeat(t.columns.len()));
        text.push('\n');
        for row in &t.rows {
            text.push_str(&format!("| {} |", row.name));
            for cell in &row.cells {
                text.push_str(&format!(" {cell} |"));
            }
            text.push('\n');
        }
        text.push('\n');
    }
    text.push_str("## Figures\n\n");
    for f in &figures {
        if let Some(name) = f.file_name().and_then(|n| n.to_str()) {
            text.push_str(&format!("![{name}]({name})\n\n"));
        }
    }
    std::fs::write(&md, text).with_context(|| format!("writing {}", md.display()))?;
    written.extend(figures);
    written.push(md);
    Ok(written)
}

/// The settings that produced an experiment's figures, for its report: target, model, case,
/// durations, period, sensor, mismatch, disturbance, every controller's gains per joint, the
/// versions, and the paper's figures when the case is the paper's.
fn settings_md(spec: &pb::ExperimentSpec, server_version: &str) -> String {
    use std::fmt::Write as _;
    let mut t = String::from("## Settings\n\n");
    let model = match spec.model.as_ref().and_then(|m| m.source.as_ref()) {
        None => "paper-arm".to_string(),
        Some(pb::arm_model_spec::Source::Preset(p)) => p.clone(),
        Some(pb::arm_model_spec::Source::Toml(_)) => "a model file (TOML, in the spec)".to_string(),
    };
    let case = match spec.case.as_ref().and_then(|c| c.kind.as_ref()) {
        Some(pb::case_spec::Kind::Preset(p)) => p.clone(),
        Some(pb::case_spec::Kind::Custom(_)) => "custom".to_string(),
        None => "paper-benchmark".to_string(),
    };
    let on_arm = spec.target != torqued::wire::arm_name::SIM_TARGET;
    let sim = spec.sim.clone().unwrap_or_default();
    let sensor = if on_arm {
        "the arm's drives (their encoders)".to_string()
    } else {
        match pb::SensorKind::try_from(sim.sensor) {
            Ok(pb::SensorKind::Hall) => "hall (quantised position, Levant differentiator)".into(),
            _ => "ideal".into(),
        }
    };
    let period = if spec.control_period_s > 0.0 {
        format!("{} s", spec.control_period_s)
    } else if on_arm {
        "the agent's own".to_string()
    } else {
        "0.001 s".to_string()
    };
    let duration = if spec.duration_s > 0.0 {
        format!("{} s", spec.duration_s)
    } else {
        "the case's own".to_string()
    };
    let m = sim.mismatch.unwrap_or_default();
    let scale = |v: f64| if v == 0.0 { 1.0 } else { v };
    let rows = [
        ("target", spec.target.clone()),
        ("model", model),
        ("case", case.clone()),
        ("duration per run", duration),
        ("control period", period),
        ("sensor", sensor),
        (
            "plant mismatch (mass, inertia, friction)",
            if on_arm {
                "a real arm".to_string()
            } else {
                format!(
                    "×{}, ×{}, ×{}",
                    scale(m.mass),
                    scale(m.inertia),
                    scale(m.friction)
                )
            },
        ),
        (
            "disturbance",
            match sim.disturbance.and_then(|d| d.kind) {
                None => "none".to_string(),
                Some(pb::disturbance::Kind::Step(s)) => {
                    format!("step from {} s: {:?} N·m", s.start_s, s.torque_nm)
                }
                Some(pb::disturbance::Kind::Sine(s)) => {
                    format!("sine {} Hz: {:?} N·m", s.frequency_hz, s.amplitude_nm)
                }
            },
        ),
        ("repetitions", spec.repetitions.max(1).to_string()),
        ("server version", format!("torqued {server_version}")),
        (
            "report made by",
            format!("torqued {}", env!("CARGO_PKG_VERSION")),
        ),
    ];
    t.push_str("| setting | value |\n|---|---|\n");
    for (k, v) in rows {
        let _ = writeln!(t, "| {k} | {v} |");
    }
    t.push('\n');
    let labels = experiment::column_labels(spec);
    for (c, label) in spec.controllers.iter().zip(&labels) {
        let preset = match &c.gains {
            Some(pb::controller_spec::Gains::Preset(p)) => format!(" (preset `{p}`)"),
            _ => " (explicit)".to_string(),
        };
        let _ = writeln!(t, "### Gains: {label}{preset}\n");
        match torqued::wire::convert::gains(c) {
            Err(e) => {
                let _ = writeln!(t, "not readable: {e}\n");
            }
            Ok(g) => {
                let (names, rows) = g.table();
                let _ = writeln!(t, "| joint | {} |", names.join(" | "));
                let _ = writeln!(t, "|---|{}", "---:|".repeat(names.len()));
                for (j, r) in rows.iter().enumerate() {
                    let cells: Vec<String> = r.iter().map(|v| format!("{v:.6}")).collect();
                    let _ = writeln!(t, "| {} | {} |", j + 1, cells.join(" | "));
                }
                t.push('\n');
            }
        }
    }
    if case == "paper-benchmark" {
        // The paper's own arm: its experiment (hall sensors) or its simulation (ideal).
        let experiment_tables = on_arm || sim.sensor == pb::SensorKind::Hall as i32;
        let (which, preset) = if experiment_tables {
            (
                "Tables 12–14 (its experiment on the hall-sensor arm)",
                "paper-experiment",
            )
        } else {
            ("Tables 7–9 (its simulation)", "paper-sim")
        };
        let _ = writeln!(
            t,
            "### The paper's figures for this case: {which}\n\n| controller | convergence (s), joints 1–4 | chattering (N·m), joints 1–4 | terminal RMSE (mm) x, y, z, distance |\n|---|---|---|---|"
        );
        for (c, label) in spec.controllers.iter().zip(&labels) {
            let kind = match pb::ControllerKind::try_from(c.kind) {
                Ok(pb::ControllerKind::Fontsm) => ControllerKind::Fontsm,
                Ok(pb::ControllerKind::FontsmSta) => ControllerKind::FontsmSta,
                _ => ControllerKind::DfontsmSta,
            };
            if let Some(p) = torqued::reproduce::paper_figures(kind, preset) {
                let _ = writeln!(
                    t,
                    "| {label} | {:?} | {:?} | {:?} |",
                    p.convergence_s, p.chattering_nm, p.terminal_rmse_mm
                );
            }
        }
        t.push('\n');
    }
    t
}

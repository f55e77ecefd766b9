//! `torqued sweep`: robustness maps. The three controllers on a case over a grid of one or two
//! parameters ([`torqued::sweep`]), the cells spread over the machine's cores
//! ([`torqued::sweep_pool`]), printed as tables, or as one JSON object; `--out` writes
//! `sweep.csv` (one row per point × controller) and a PNG per metric.
//!
//! Case, duration and sensor are read as `torqued reproduce` reads them.

use std::fmt::Write as _;
use std::io::{IsTerminal, Write as _};
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result};
use serde_json::json;
use torqued::closed_loop::ClosedLoopConfig;
use torqued::control::{ControllerGains, ControllerKind};
use torqued::figures::Figures;
use torqued::sweep::{Axis, Outcome, Progress, SweepConfig, SweepResult};
use torqued::sweep_pool;

use super::plots::{self, SweepMetric};
use super::reproduce_cmd::{case_from_flags, sensor_from_flag};

#[derive(clap::Args, Debug)]
pub struct SweepArgs {
    /// The first axis: NAME=START:STOP:STEP or NAME=V1,V2,… with NAME one of delay-periods,
    /// mismatch-pct, hall-resolution-deg, drive-increments, period-ms, disturbance-nm.
    #[arg(long, value_name = "NAME=RANGE", allow_hyphen_values = true)]
    param: String,
    /// A second axis (a 2-D grid, the first axis outermost).
    #[arg(long, value_name = "NAME=RANGE", allow_hyphen_values = true)]
    param2: Option<String>,
    /// The benchmark case.
    #[arg(long, default_value = "paper-benchmark", value_parser = ["paper-benchmark", "offset-start"])]
    case: String,
    /// The arm: a built-in model (paper-arm, paper-arm-geared) or a model file.
    #[arg(long, default_value = "paper-arm", value_name = "NAME|FILE")]
    model: String,
    /// The sensor model between plant and controller.
    #[arg(long, default_value = "ideal", value_parser = ["ideal", "hall", "drive", "drive-rpm"])]
    sensor: String,
    /// The gain preset of all three controllers (Tables 5–6 or 10–11), or `tuned`: the gains
    /// `torqued tune` found (the committed examples/tuned-gains.toml, or --tuned-file).
    #[arg(long, default_value = "paper-sim", value_parser = ["paper-sim", "paper-experiment", "tuned"])]
    gains: String,
    /// With `--gains tuned`: a gains file written by `torqued tune --out`.
    #[arg(long, value_name = "FILE")]
    tuned_file: Option<std::path::PathBuf>,
    /// Simulated time per run, s (default: the case's 10 s).
    #[arg(long, allow_negative_numbers = true)]
    duration: Option<f64>,
    /// The sine disturbance's frequency where disturbance-nm is swept, Hz.
    #[arg(long, default_value_t = torqued::sweep::DEFAULT_DISTURBANCE_FREQUENCY_HZ, allow_negative_numbers = true)]
    disturbance_hz: f64,
    /// Worker threads (default: the machine's cores).
    #[arg(long)]
    threads: Option<usize>,
    /// Write sweep.csv and one PNG per metric into this directory.
    #[arg(long, value_name = "DIR")]
    out: Option<PathBuf>,
    /// Print exactly one JSON object instead of the tables.
    #[arg(long)]
    json: bool,
}

fn max(v: &[f64]) -> f64 {
    v.iter().copied().fold(0.0, f64::max)
}

/// The metrics of the tables and figures; the CSV and JSON carry every figure.
const METRICS: [SweepMetric; 3] = [
    SweepMetric {
        file: "terminal_rmse.png",
        title: "Terminal RMSE (distance)",
        label: "terminal RMSE (mm)",
        value: |f: &Figures| f.terminal_rmse_mm.distance,
    },
    SweepMetric {
        file: "chattering.png",
        title: "Chattering, whole run, max over joints",
        label: "|τ|max, t_p = 20 ms (N·m)",
        value: |f: &Figures| max(&f.chattering_nm),
    },
    SweepMetric {
        file: "chattering_after_1s.png",
        title: "Chattering after the first second, max over joints",
        label: "|τ|max, t_p = 20 ms (N·m)",
        value: |f: &Figures| max(&f.chattering_after_1s_nm),
    },
];

/// A cell's value in a table: the number, or why there is none.
fn shown(o: &Outcome, metric: &SweepMetric) -> String {
    match o {
        Outcome::Ran { figures } => format!("{:.4}", (metric.value)(figures)),
        other => other.status().to_string(),
    }
}

fn render_tables(r: &SweepResult) -> String {
    let mut out = String::new();
    let nc = r.controllers.len();
    if let [axis] = &r.axes[..] {
        for m in &METRICS {
            let _ = writeln!(out, "{} ({})", m.title, m.label);
            let _ = write!(out, "{:>16}", axis.param.name());
            for k in &r.controllers {
                let _ = write!(out, "{:>14}", k.label());
            }
            out.push('\n');
            for (p, v) in axis.values.iter().enumerate() {
                let _ = write!(out, "{v:>16}");
                for c in 0..nc {
                    let _ = write!(out, "{:>14}", shown(&r.cells[p * nc + c].outcome, m));
                }
                out.push('\n');
            }
            out.push('\n');
        }
    } else {
        let (ya, xa) = (&r.axes[0], &r.axes[1]);
        for m in &METRICS {
            for (c, k) in r.controllers.iter().enumerate() {
                let _ = writeln!(
                    out,
                    "{}, {} ({}); rows {}, columns {}",
                    m.title,
                    k.label(),
                    m.label,
                    ya.param.name(),
                    xa.param.name()
                );
                let _ = write!(out, "{:>12}", "");
                for v in &xa.values {
                    let _ = write!(out, "{v:>12}");
                }
                out.push('\n');
                for (j, y) in ya.values.iter().enumerate() {
                    let _ = write!(out, "{y:>12}");
                    for i in 0..xa.values.len() {
                        let cell = &r.cells[(j * xa.values.len() + i) * nc + c];
                        let _ = write!(out, "{:>12}", shown(&cell.outcome, m));
                    }
                    out.push('\n');
                }
                out.push('\n');
            }
        }
    }
    out
}

fn write_csv(dir: &Path, r: &SweepResult, dof: usize) -> Result<PathBuf> {
    let path = dir.join("sweep.csv");
    let file =
        std::fs::File::create(&path).with_context(|| format!("creating {}", path.display()))?;
    let mut w = std::io::BufWriter::new(file);
    let mut header: Vec<String> = r.axes.iter().map(|a| a.param.column()).collect();
    header.extend(
        [
            "controller",
            "status",
            "terminal_rmse_x_mm",
            "terminal_rmse_y_mm",
            "terminal_rmse_z_mm",
            "terminal_rmse_distance_mm",
            "chattering_max_nm",
            "chattering_after_1s_max_nm",
        ]
        .map(String::from),
    );
    for (what, unit) in [
        ("chattering", "nm"),
        ("chattering_after_1s", "nm"),
        ("joint_rmse", "deg"),
        ("max_abs_torque", "nm"),
    ] {
        header.extend((1..=dof).map(|i| format!("{what}{i}_{unit}")));
    }
    header.extend(["diverged_at_s", "reason"].map(String::from));
    writeln!(w, "{}", header.join(","))?;
    for cell in &r.cells {
        let mut row: Vec<String> = cell.values.iter().map(f64::to_string).collect();
        row.push(cell.controller.id().into());
        row.push(cell.outcome.status().into());
        let blank = 6 + 4 * dof;
        match &cell.outcome {
            Outcome::Ran { figures: f } => {
                let t = f.terminal_rmse_mm;
                row.extend([t.x, t.y, t.z, t.distance].map(|v| v.to_string()));
                row.push(max(&f.chattering_nm).to_string());
                row.push(max(&f.chattering_after_1s_nm).to_string());
                for v in [
                    &f.chattering_nm,
                    &f.chattering_after_1s_nm,
                    &f.joint_rmse_deg,
                    &f.max_abs_torque_nm,
                ] {
                    row.extend(v.iter().map(f64::to_string));
                }
                row.extend([String::new(), String::new()]);
            }
            Outcome::Diverged { t_s, reason } => {
                row.extend(std::iter::repeat_n(String::new(), blank));
                row.push(t_s.to_string());
                row.push(csv_text(reason));
            }
            Outcome::Failed { reason } => {
                row.extend(std::iter::repeat_n(String::new(), blank));
                row.push(String::new());
                row.push(csv_text(reason));
            }
        }
        writeln!(w, "{}", row.join(","))?;
    }
    w.flush()
        .with_context(|| format!("writing {}", path.display()))?;
    Ok(path)
}

/// A free-text CSV field, quoted.
fn csv_text(s: &str) -> String {
    format!("\"{}\"", s.replace('"', "\"\""))
}

fn cell_json(cell: &torqued::sweep::Cell, r: &SweepResult) -> serde_json::Value {
    let values: serde_json::Map<String, serde_json::Value> = r
        .axes
        .iter()
        .zip(&cell.values)
        .map(|(a, v)| (a.param.name().to_string(), json!(v)))
        .collect();
    let mut o = json!({
        "point": cell.point,
        "values": values,
        "controller": cell.controller.id(),
        "status": cell.outcome.status(),
    });
    match &cell.outcome {
        Outcome::Ran { figures: f } => {
            o["figures"] = json!({
                "convergence_s": f.convergence_s,
                "chattering_nm": f.chattering_nm,
                "chattering_after_1s_nm": f.chattering_after_1s_nm,
                "joint_rmse_deg": f.joint_rmse_deg,
                "terminal_rmse_mm": f.terminal_rmse_mm,
                "max_abs_torque_nm": f.max_abs_torque_nm,
                "torque_squared_integral_nm2_s": f.torque_squared_integral_nm2_s,
            });
        }
        Outcome::Diverged { t_s, reason } => {
            o["diverged_at_s"] = json!(t_s);
            o["reason"] = json!(reason);
        }
        Outcome::Failed { reason } => o["reason"] = json!(reason),
    }
    o
}

/// Progress on stderr: a counter on a terminal, a line per 10 % otherwise.
fn progress_reporter(started: Instant) -> impl FnMut(Progress) {
    let tty = std::io::stderr().is_terminal();
    let mut shown_tenth = 0;
    move |p: Progress| {
        let tenth = p.done * 10 / p.total.max(1);
        if tty {
            eprint!(
                "\rsweep: {}/{} runs, {:.1} s",
                p.done,
                p.total,
                started.elapsed().as_secs_f64()
            );
            if p.done == p.total {
                eprintln!();
            }
            let _ = std::io::stderr().flush();
        } else if tenth > shown_tenth {
            shown_tenth = tenth;
            eprintln!(
                "sweep: {}/{} runs ({} %), {:.1} s",
                p.done,
                p.total,
                tenth * 10,
                started.elapsed().as_secs_f64()
            );
        }
    }
}

pub fn run(args: &SweepArgs) -> Result<()> {
    let case = case_from_flags(&args.case, args.duration)?;
    let sensor = sensor_from_flag(&args.sensor)?;
    let model = super::model_from_flag(&args.model)?;
    let mut axes = vec![Axis::parse(&args.param).context("--param")?];
    if let Some(p2) = &args.param2 {
        let second = Axis::parse(p2).context("--param2")?;
        anyhow::ensure!(
            second.param != axes[0].param,
            "--param2: {} is already --param's",
            second.param.name()
        );
        axes.push(second);
    }
    let f = args.disturbance_hz;
    anyhow::ensure!(
        f.is_finite() && f > 0.0,
        "--disturbance-hz: must be > 0, got {f}"
    );
    let threads = match args.threads {
        Some(0) => anyhow::bail!("--threads: must be ≥ 1, got 0"),
        Some(n) => n,
        None => sweep_pool::default_threads(),
    };
    if args.tuned_file.is_some() && args.gains != "tuned" {
        anyhow::bail!("--tuned-file: only with --gains tuned");
    }
    let tuned = if args.gains == "tuned" {
        Some(super::tune_cmd::load_gains_file(args.tuned_file.as_deref())?.gains)
    } else {
        None
    };
    let gains: Vec<ControllerGains> = ControllerKind::ALL
        .iter()
        .map(|k| match &tuned {
            Some(t) => t.iter().find(|g| g.kind() == *k).cloned().with_context(|| {
                format!("--gains tuned: the gains file has no {} controller", k.id())
            }),
            None => ControllerGains::preset(*k, &args.gains)
                .with_context(|| format!("--gains: unknown preset '{}'", args.gains)),
        })
        .collect::<Result<_>>()?;
    let mut cfg = SweepConfig::new(ClosedLoopConfig::new(case.clone(), sensor), axes);
    cfg.disturbance_frequency_hz = f;
    let started = Instant::now();
    let mut progress = progress_reporter(started);
    let result = sweep_pool::run(&model, &gains, &cfg, threads, &mut progress).map_err(|e| {
        match e {
            // The sensor needs what the model lacks: the flags that chose them.
            torqued::sweep::SweepError::Config(_) => {
                anyhow::anyhow!("--sensor {} on --model {}: {e}", args.sensor, args.model)
            }
            torqued::sweep::SweepError::Axis { ref spec, .. } => {
                let flag = match cfg.axes.get(1) {
                    Some(a) if a.param.name() == spec => "--param2",
                    _ => "--param",
                };
                anyhow::anyhow!("{flag}: {e}")
            }
            other => anyhow::Error::new(other),
        }
    })?;
    let elapsed = started.elapsed();
    let mut written = Vec::new();
    if let Some(dir) = &args.out {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        written.push(write_csv(dir, &result, model.dof())?);
        let subtitle = format!(
            "{}, {}, {} sensor, {} gains",
            case.name,
            model.name(),
            sensor.name(),
            args.gains
        );
        written.extend(plots::write_sweep(dir, &result, &METRICS, &subtitle)?);
    }
    if args.json {
        let warnings: serde_json::Map<String, serde_json::Value> = result
            .controllers
            .iter()
            .zip(&result.warnings)
            .map(|(k, w)| (k.id().to_string(), json!(w)))
            .collect();
        let doc = json!({
            "case": case.name,
            "model": model.name(),
            "sensor": sensor.name(),
            "gains": args.gains,
            "duration_s": case.duration_s,
            "disturbance_frequency_hz": cfg.disturbance_frequency_hz,
            "axes": result.axes.iter().map(|a| json!({"param": a.param.name(), "values": a.values})).collect::<Vec<_>>(),
            "controllers": result.controllers.iter().map(ControllerKind::id).collect::<Vec<_>>(),
            "warnings": warnings,
            "cells": result.cells.iter().map(|c| cell_json(c, &result)).collect::<Vec<_>>(),
        });
        println!("{doc}");
        return Ok(());
    }
    let axes: Vec<String> = result
        .axes
        .iter()
        .map(|a| format!("{} × {}", a.param.name(), a.values.len()))
        .collect();
    println!(
        "torqued sweep: case {}, model {}, sensor {}, gains {}, {} s per run; {} — {} runs in {:.1} s wall on {} threads\n",
        case.name,
        model.name(),
        sensor.name(),
        args.gains,
        case.duration_s,
        axes.join(" by "),
        result.cells.len(),
        elapsed.as_secs_f64(),
        threads
    );
    print!("{}", render_tables(&result));
    for (k, w) in result.controllers.iter().zip(&result.warnings) {
        for w in w {
            println!("warning ({}): {w}", k.label());
        }
    }
    for p in written {
        println!("wrote {}", p.display());
    }
    Ok(())
}

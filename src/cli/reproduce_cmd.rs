//! `torqued reproduce`: the paper's comparison in the simulator, printed like Tables 7–9 with the
//! paper's figures beside ours, a line on the claims, optional CSV and PNG output.

use std::fmt::Write as _;
use std::io::Write as _;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result};
use serde_json::json;
use torqued::control::ControllerKind;
use torqued::model::ArmModel;
use torqued::reproduce::{self, paper_figures, ReproduceConfig, Run};
use torqued::sim::SensorModel;
use torqued::trajectory::Case;

use super::plots;

#[derive(clap::Args, Debug)]
pub struct ReproduceArgs {
    /// The benchmark case.
    #[arg(long, default_value = "paper-benchmark", value_parser = ["paper-benchmark", "offset-start"])]
    case: String,
    /// The gain preset (Tables 5–6 or 10–11), or `tuned`: the gains `torqued tune` found (the
    /// committed examples/tuned-gains.toml, or --tuned-file) beside the preset the tuning started
    /// from, on the tuning's own case, model, sensor, delay and duration.
    #[arg(long, default_value = "paper-sim", value_parser = ["paper-sim", "paper-experiment", "tuned"])]
    gains: String,
    /// With `--gains tuned`: a gains file written by `torqued tune --out`.
    #[arg(long, value_name = "FILE")]
    tuned_file: Option<PathBuf>,
    /// The sensor model between plant and controller (the paper's simulation tables: ideal).
    #[arg(long, default_value = "ideal", value_parser = ["ideal", "hall"])]
    sensor: String,
    /// Simulated time, s (default: the case's 10 s).
    #[arg(long, allow_negative_numbers = true)]
    duration: Option<f64>,
    /// Write one CSV per controller and PNG plots into this directory.
    #[arg(long, value_name = "DIR")]
    out: Option<PathBuf>,
    /// Print exactly one JSON object instead of the tables.
    #[arg(long)]
    json: bool,
}

const JOINTS: [&str; 4] = ["Joint one", "Joint two", "Joint three", "Joint four"];

fn cell(ours: Option<f64>, paper: Option<f64>, digits: usize) -> String {
    let o = ours.map_or("never".to_string(), |v| format!("{v:.digits$}"));
    match paper {
        Some(p) => format!("{o:>9} ({p:.digits$})"),
        None => format!("{o:>9}"),
    }
}

fn table(out: &mut String, title: &str, rows: &[(String, [String; 3])]) {
    let _ = writeln!(out, "{title}");
    let _ = writeln!(
        out,
        "{:<12}{:>22}{:>22}{:>22}",
        "", "DFONTSM-STA", "FONTSM-STA", "FONTSM"
    );
    // "(paper)" only where the cells carry the paper's figure.
    let with_paper = rows.iter().any(|(_, c)| c.iter().any(|x| x.contains('(')));
    let sub = if with_paper { "ours (paper)" } else { "ours" };
    let _ = writeln!(out, "{:<12}{:>22}{:>22}{:>22}", "", sub, sub, sub);
    for (name, cells) in rows {
        let _ = writeln!(
            out,
            "{name:<12}{:>22}{:>22}{:>22}",
            cells[0], cells[1], cells[2]
        );
    }
    out.push('\n');
}

fn render_tables(runs: &[Run], gains: &str) -> String {
    let sim = gains == "paper-sim";
    let (t_conv, t_chat, t_term) = if sim { (7, 8, 9) } else { (12, 13, 14) };
    let paper = |k: ControllerKind| paper_figures(k, gains);
    let mut out = String::new();
    let rows: Vec<(String, [String; 3])> = (0..4)
        .map(|i| {
            let cells = [0, 1, 2].map(|r| {
                let run = &runs[r];
                cell(
                    run.metrics.convergence_s[i],
                    paper(run.kind).map(|p| p.convergence_s[i]),
                    3,
                )
            });
            (JOINTS[i].to_string(), cells)
        })
        .collect();
    table(
        &mut out,
        &format!("Table {t_conv}. Convergence time (s): |e| ≤ 0.5° (joints 1–2), ≤ 1° (joints 3–4), until the end"),
        &rows,
    );
    let rows: Vec<(String, [String; 3])> = (0..4)
        .map(|i| {
            let cells = [0, 1, 2].map(|r| {
                let run = &runs[r];
                cell(
                    Some(run.metrics.chattering_nm[i]),
                    paper(run.kind).map(|p| p.chattering_nm[i]),
                    4,
                )
            });
            (JOINTS[i].to_string(), cells)
        })
        .collect();
    table(
        &mut out,
        &format!("Table {t_chat}. Chattering |τ|max, t_p = 20 ms, whole run (N·m)"),
        &rows,
    );
    let rows: Vec<(String, [String; 3])> = (0..4)
        .map(|i| {
            let cells =
                [0, 1, 2].map(|r| cell(Some(runs[r].metrics.chattering_after_1s_nm[i]), None, 4));
            (JOINTS[i].to_string(), cells)
        })
        .collect();
    table(
        &mut out,
        "      The same after the first second (ours only; the paper gives none)",
        &rows,
    );
    let names = ["Axis x", "Axis y", "Axis z", "Distance"];
    let rows: Vec<(String, [String; 3])> = (0..4)
        .map(|a| {
            let cells = [0, 1, 2].map(|r| {
                let t = runs[r].metrics.terminal_rmse_mm;
                let ours = [t.x, t.y, t.z, t.distance][a];
                cell(
                    Some(ours),
                    paper(runs[r].kind).map(|p| p.terminal_rmse_mm[a]),
                    4,
                )
            });
            (names[a].to_string(), cells)
        })
        .collect();
    table(
        &mut out,
        &format!("Table {t_term}. Terminal position RMSE (mm)"),
        &rows,
    );
    out
}

fn write_csv(dir: &Path, run: &Run) -> Result<PathBuf> {
    let path = dir.join(format!("{}.csv", run.kind.id()));
    let file =
        std::fs::File::create(&path).with_context(|| format!("creating {}", path.display()))?;
    let mut w = std::io::BufWriter::new(file);
    let rec = &run.recording;
    let n = rec.dof;
    let mut header = String::from("t_s");
    for i in 1..=n {
        let _ = write!(
            header,
            ",q_d{i}_rad,q{i}_rad,e{i}_rad,tau{i}_nm,s{i},k_star{i}"
        );
    }
    header.push_str(",tip_x_m,tip_y_m,tip_z_m,tip_d_x_m,tip_d_y_m,tip_d_z_m");
    writeln!(w, "{header}")?;
    for k in 0..rec.t_s.len() {
        let mut line = format!("{}", rec.t_s[k]);
        for i in 0..n {
            let _ = write!(
                line,
                ",{},{},{},{},{},{}",
                rec.q_d[k][i],
                rec.q[k][i],
                rec.q_d[k][i] - rec.q[k][i],
                rec.tau_nm[k][i],
                rec.s[k][i],
                rec.k_star[k][i]
            );
        }
        for v in rec.tip_m[k].iter().chain(&rec.tip_d_m[k]) {
            let _ = write!(line, ",{v}");
        }
        writeln!(w, "{line}")?;
    }
    w.flush()
        .with_context(|| format!("writing {}", path.display()))?;
    Ok(path)
}

/// `--case NAME` and `--duration S` (also `torqued sweep`'s).
pub(super) fn case_from_flags(name: &str, duration_s: Option<f64>) -> Result<Case> {
    let mut case = Case::preset(name).with_context(|| format!("--case: unknown case '{name}'"))?;
    if let Some(d) = duration_s {
        if !(d.is_finite() && d > 0.0 && d <= 3600.0) {
            anyhow::bail!("--duration: must be in (0, 3600] s, got {d}");
        }
        case.duration_s = d;
    }
    Ok(case)
}

/// `--sensor NAME` (also `torqued sweep`'s).
pub(super) fn sensor_from_flag(name: &str) -> Result<SensorModel> {
    SensorModel::by_name(name).with_context(|| format!("--sensor: unknown '{name}'"))
}

pub fn run(args: &ReproduceArgs) -> Result<()> {
    if args.gains == "tuned" {
        return run_tuned(args);
    }
    if args.tuned_file.is_some() {
        anyhow::bail!("--tuned-file: only with --gains tuned");
    }
    let case = case_from_flags(&args.case, args.duration)?;
    let sensor = sensor_from_flag(&args.sensor)?;
    let arm = ArmModel::paper_arm();
    let cfg = ReproduceConfig {
        case: case.clone(),
        gains: args.gains.clone(),
        sensor,
    };
    let started = Instant::now();
    let runs = reproduce::run_all(&arm, &cfg)?;
    let elapsed = started.elapsed();
    let claims = reproduce::claims(&runs);
    let mut written = Vec::new();
    if let Some(dir) = &args.out {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        for r in &runs {
            written.push(write_csv(dir, r)?);
        }
        written.extend(plots::write_all(dir, &runs)?);
    }
    if args.json {
        let mut out = serde_json::Map::new();
        for r in &runs {
            let m = &r.metrics;
            out.insert(
                r.kind.id().to_string(),
                json!({
                    "convergence_s": m.convergence_s,
                    "chattering_nm": m.chattering_nm,
                    "chattering_after_1s_nm": m.chattering_after_1s_nm,
                    "joint_rmse_deg": m.joint_rmse_deg,
                    "terminal_rmse_mm": m.terminal_rmse_mm,
                    "max_abs_torque_nm": m.max_abs_torque_nm,
                    "torque_squared_integral_nm2_s": m.torque_squared_integral_nm2_s,
                    "warnings": r.warnings,
                }),
            );
        }
        let doc = json!({
            "case": case.name,
            "gains": args.gains,
            "sensor": sensor.name(),
            "duration_s": case.duration_s,
            "runs": out,
            "claims": claims,
        });
        println!("{doc}");
        return Ok(());
    }
    println!(
        "torqued reproduce: case {}, gains {}, sensor {}, {} s simulated per controller ({:.2} s wall for all three)\n",
        case.name,
        args.gains,
        sensor.name(),
        case.duration_s,
        elapsed.as_secs_f64()
    );
    print!("{}", render_tables(&runs, &args.gains));
    for r in &runs {
        for w in &r.warnings {
            println!("warning ({}): {w}", r.kind.label());
        }
    }
    println!();
    print_claims("on our model", &claims);
    for p in written {
        println!("wrote {}", p.display());
    }
    Ok(())
}

fn print_claims(what: &str, claims: &[reproduce::Claim]) {
    let held = claims.iter().filter(|c| c.held).count();
    println!(
        "Claims of the paper {what}: {held} of {} held.",
        claims.len()
    );
    for c in claims {
        println!(
            "  [{}] {}: {}",
            if c.held { "held" } else { "did not hold" },
            c.claim,
            c.detail
        );
    }
}

/// `--gains tuned`: the tuning's start preset and the tuned gains, on the tuning's own setup;
/// both tables, both verdicts, and each tuned controller's objective recomputed beside the one
/// its tuning reported (they agree: the simulation is deterministic).
fn run_tuned(args: &ReproduceArgs) -> Result<()> {
    use super::tune_cmd;
    let file = tune_cmd::load_gains_file(args.tuned_file.as_deref())?;
    let s = &file.setup;
    let model = tune_cmd::load_model(&s.model)?;
    let mut order = Vec::new();
    for kind in ControllerKind::ALL {
        let g = file
            .gains
            .iter()
            .find(|g| g.kind() == kind)
            .with_context(|| format!("the gains file has no {} controller", kind.id()))?;
        order.push(g.clone());
    }
    // The same closed loop as every tuning candidate's.
    let problem = tune_cmd::problem(&model, s, ControllerKind::DfontsmSta)?;
    let loop_cfg = problem.closed_loop.clone();
    let started = Instant::now();
    let preset_gains = ControllerKind::ALL
        .into_iter()
        .map(|k| {
            torqued::control::ControllerGains::preset(k, &s.start)
                .with_context(|| format!("the gains file's start preset '{}'", s.start))
        })
        .collect::<Result<Vec<_>>>()?;
    let preset_runs = reproduce::run_gains(&model, &loop_cfg, preset_gains)?;
    let tuned_runs = reproduce::run_gains(&model, &loop_cfg, order)?;
    let elapsed = started.elapsed();
    let objective = |r: &Run| s.objective.score(&r.metrics);
    let reported = |r: &Run| {
        file.reported
            .iter()
            .find(|(k, _)| k == r.kind.id())
            .map(|(_, v)| *v)
    };
    let (preset_claims, tuned_claims) = (
        reproduce::claims(&preset_runs),
        reproduce::claims(&tuned_runs),
    );
    if args.json {
        let runs = |rs: &[Run]| {
            rs.iter()
                .map(|r| {
                    (
                        r.kind.id().to_string(),
                        json!({
                            "convergence_s": r.metrics.convergence_s,
                            "chattering_nm": r.metrics.chattering_nm,
                            "terminal_rmse_mm": r.metrics.terminal_rmse_mm,
                            "max_abs_torque_nm": r.metrics.max_abs_torque_nm,
                            "objective": objective(r),
                            "reported_objective": reported(r),
                        }),
                    )
                })
                .collect::<serde_json::Map<_, _>>()
        };
        println!(
            "{}",
            json!({
                "case": s.case, "model": s.model, "sensor": s.sensor,
                "delay_periods": s.delay_periods, "duration_s": s.duration_s,
                "budget": s.settings.budget_runs, "seed": s.settings.seed,
                "start": s.start,
                "chattering_weight_mm_per_nm": s.objective.chattering_weight_mm_per_nm,
                "preset": runs(&preset_runs), "tuned": runs(&tuned_runs),
                "preset_claims": preset_claims, "tuned_claims": tuned_claims,
            })
        );
        return Ok(());
    }
    // Beside ours, the paper's figures of the setting closest to this one: its experiment
    // (Tables 12–14) for quantised sensors, its simulation (Tables 7–9) for ideal ones.
    let paper_tables = if s.sensor == "ideal" {
        "paper-sim"
    } else {
        "paper-experiment"
    };
    println!(
        "torqued reproduce --gains tuned: case {}, model {}, sensor {}, delay {} periods, {} s per run \
         ({:.2} s wall for all six runs)",
        s.case,
        s.model,
        s.sensor,
        s.delay_periods,
        s.duration_s,
        elapsed.as_secs_f64()
    );
    println!(
        "Tuning: CMA-ES, budget {} runs per controller, seed {}, from the {} gains; objective: terminal \
         RMSE distance (mm) + {} × mean chattering index (N·m) + 1000 × torque-limit excess. Paper \
         figures in brackets: {}.\n",
        s.settings.budget_runs,
        s.settings.seed,
        s.start,
        s.objective.chattering_weight_mm_per_nm,
        if paper_tables == "paper-sim" {
            "Tables 7–9 (its simulation)"
        } else {
            "Tables 12–14 (its experiment)"
        }
    );
    println!("== The paper's {} gains ==\n", s.start);
    print!("{}", render_tables(&preset_runs, paper_tables));
    print_claims(&format!("with the {} gains", s.start), &preset_claims);
    println!("\n== Gains tuned on this twin, the same budget for each controller ==\n");
    print!("{}", render_tables(&tuned_runs, paper_tables));
    print_claims("with the tuned gains", &tuned_claims);
    println!();
    for r in &tuned_runs {
        let j = objective(r);
        match reported(r) {
            Some(rep) => println!(
                "{}: objective {j:.6} (its tuning reported {rep:.6}){}",
                r.kind.label(),
                if j == rep {
                    ""
                } else {
                    " — differs: the simulation changed since the tuning, re-run torqued tune"
                }
            ),
            None => println!("{}: objective {j:.6}", r.kind.label()),
        }
    }
    Ok(())
}

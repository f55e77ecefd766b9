//! `torqued tune`: CMA-ES over a controller's gains on a simulated case (`torqued::tune`), with
//! progress on stderr, the tuned gains as JSON (`--json`) or a table, and a gains file (`--out`)
//! that `torqued reproduce --gains tuned` and experiment specs read.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use serde_json::{json, Value};
use torqued::closed_loop::ClosedLoopConfig;
use torqued::control::{ControllerGains, ControllerKind};
use torqued::experiment::plan;
use torqued::model::ArmModel;
use torqued::sim::SensorModel;
use torqued::trajectory::Case;
use torqued::tune::{self, Settings, Tuned};
use torqued::tuning::{Objective, Problem};
use torqued::wire::proto::v1 as pb;

#[derive(clap::Args, Debug)]
pub struct TuneArgs {
    /// dfontsm_sta, fontsm_sta, fontsm, or `all` (the three in turn, same budget and seed).
    #[arg(long)]
    controller: String,
    /// The benchmark case.
    #[arg(long, default_value = "paper-benchmark")]
    case: String,
    /// A built-in model (paper-arm, paper-arm-geared) or a model file (TOML): the plant and the
    /// controller's nominal model.
    #[arg(long, default_value = "paper-arm")]
    model: String,
    /// The sensor model (ideal, hall, drive, drive-rpm; drive needs a geared model).
    #[arg(long, default_value = "hall")]
    sensor: String,
    /// Control path delay, periods (whole or fractional, 0 to 16).
    #[arg(long, default_value_t = 0.0, allow_negative_numbers = true)]
    delay_periods: f64,
    /// Simulated runs in all; CMA-ES uses whole generations of λ = 4 + ⌊3 ln 12⌋ = 11.
    #[arg(long, default_value_t = 200)]
    budget: usize,
    /// The optimiser's seed: the same seed (and settings) gives the same gains.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Simulated time per run, s (default: the case's 10 s).
    #[arg(long, allow_negative_numbers = true)]
    duration: Option<f64>,
    /// The gain preset the search starts from (and whose exponents it keeps).
    #[arg(long, default_value = "paper-sim")]
    start: String,
    /// Objective millimetres per N·m of mean chattering index.
    #[arg(long, default_value_t = 1.0)]
    chattering_weight: f64,
    /// |τ| limit on every joint, N·m (default: the model's joint torque limits; none on paper-arm).
    #[arg(long)]
    torque_limit_nm: Option<f64>,
    /// Threads scoring a generation's candidates [default: the machine's cores].
    #[arg(long)]
    threads: Option<usize>,
    /// Write the tuned gains to this file (TOML: `[tuning]` and `[[controllers]]`).
    #[arg(long, value_name = "FILE")]
    out: Option<PathBuf>,
    /// Print exactly one JSON object instead of the table.
    #[arg(long)]
    json: bool,
    /// Submit the job to this server's queue (http://HOST:PORT or https://…; token and CA as
    /// `torqued experiment` finds them: TORQUED_TOKEN, TORQUED_CA, the client config file) and
    /// wait for it, instead of tuning here: its workers — every replica's, on PostgreSQL —
    /// score the candidates. The same seed gives the same gains either way. Sensors `ideal`
    /// and `hall`, no delay, the model's own torque limits.
    #[arg(long, value_name = "URL")]
    target: Option<String>,
}

/// Everything a tuning result depends on besides the controller: written with the result.
#[derive(Debug, Clone)]
pub struct Setup {
    pub case: String,
    pub model: String,
    pub sensor: String,
    pub delay_periods: f64,
    pub duration_s: f64,
    pub start: String,
    pub settings: Settings,
    pub objective: Objective,
}

/// The problem of tuning `kind` under `setup`, on `model`.
pub fn problem(model: &ArmModel, setup: &Setup, kind: ControllerKind) -> Result<Problem> {
    let mut case = Case::preset(&setup.case).with_context(|| {
        format!(
            "--case: unknown case '{}' ({})",
            setup.case,
            Case::PRESETS.join(", ")
        )
    })?;
    case.duration_s = setup.duration_s;
    let sensor = SensorModel::by_name(&setup.sensor).with_context(|| {
        format!(
            "--sensor: unknown '{}' (ideal, hall, drive, drive-rpm)",
            setup.sensor
        )
    })?;
    let mut closed_loop = ClosedLoopConfig::new(case, sensor);
    closed_loop.plant.control_delay_periods = setup.delay_periods;
    let start = ControllerGains::preset(kind, &setup.start).with_context(|| {
        format!(
            "--start: unknown gain preset '{}' ({})",
            setup.start,
            ControllerGains::PRESETS.join(", ")
        )
    })?;
    Ok(Problem {
        model: model.clone(),
        start,
        closed_loop,
        objective: setup.objective.clone(),
    })
}

/// A built-in model by name, or a model file.
pub fn load_model(name: &str) -> Result<ArmModel> {
    super::model_from_flag(name)
}

fn kinds(arg: &str) -> Result<Vec<ControllerKind>> {
    if arg == "all" {
        return Ok(ControllerKind::ALL.to_vec());
    }
    let k = ControllerKind::by_id(&arg.replace('-', "_")).with_context(|| {
        format!("--controller: unknown '{arg}' (dfontsm_sta, fontsm_sta, fontsm, all)")
    })?;
    Ok(vec![k])
}

pub fn run(args: &TuneArgs) -> Result<()> {
    let kinds = kinds(&args.controller)?;
    let model = load_model(&args.model)?;
    let case = Case::preset(&args.case).with_context(|| {
        format!(
            "--case: unknown case '{}' ({})",
            args.case,
            Case::PRESETS.join(", ")
        )
    })?;
    let duration_s = args.duration.unwrap_or(case.duration_s);
    if !(duration_s.is_finite() && duration_s > 0.0 && duration_s <= 3600.0) {
        bail!("--duration: must be in (0, 3600] s, got {duration_s}");
    }
    if !(args.chattering_weight.is_finite() && args.chattering_weight >= 0.0) {
        bail!(
            "--chattering-weight: must be a finite number ≥ 0, got {}",
            args.chattering_weight
        );
    }
    let mut objective = Objective::for_model(&model);
    objective.chattering_weight_mm_per_nm = args.chattering_weight;
    if let Some(l) = args.torque_limit_nm {
        if !(l.is_finite() && l > 0.0) {
            bail!("--torque-limit-nm: must be a finite number > 0, got {l}");
        }
        objective.torque_limits_nm = vec![Some(l); model.dof()];
    }
    let setup = Setup {
        case: args.case.clone(),
        model: args.model.clone(),
        sensor: args.sensor.clone(),
        delay_periods: args.delay_periods,
        duration_s,
        start: args.start.clone(),
        settings: Settings {
            budget_runs: args.budget,
            seed: args.seed,
            ..Settings::default()
        },
        objective,
    };
    let threads = args.threads.unwrap_or_else(|| {
        std::thread::available_parallelism().map_or(1, std::num::NonZeroUsize::get)
    });
    let started = Instant::now();
    let mut results = Vec::new();
    if let Some(url) = &args.target {
        results = remote(url, args, &setup, &kinds)?;
    } else {
        for kind in kinds {
            let p = problem(&model, &setup, kind)?;
            // A bad delay or sensor shows here, once, rather than as every candidate failing.
            p.run(p.start.clone())
                .map_err(|e| anyhow::anyhow!("{}: {e}", kind.label()))?;
            let t0 = Instant::now();
            let label = kind.label();
            let tuned = tune::run_local(&p, &setup.settings, threads, &mut |g| {
                eprint!(
                    "\rtorqued tune {label}: {}/{} runs, best objective {:.4}   ",
                    g.runs_done, g.runs_total, g.best_objective
                );
            })
            .with_context(|| format!("tuning {label}"))?;
            eprintln!("({:.1} s)", t0.elapsed().as_secs_f64());
            results.push(tuned);
        }
    }
    let elapsed_s = started.elapsed().as_secs_f64();
    if let Some(path) = &args.out {
        std::fs::write(path, gains_file(&setup, &results, &command_line()))
            .with_context(|| format!("--out {}", path.display()))?;
    }
    if args.json {
        let one = |t: &Tuned| result_json(t);
        let doc = if results.len() == 1 {
            let mut v = one(&results[0]);
            v["settings"] = settings_json(&setup);
            v
        } else {
            json!({
                "controllers": results.iter().map(one).collect::<Vec<_>>(),
                "settings": settings_json(&setup),
            })
        };
        println!("{doc}");
        return Ok(());
    }
    print!("{}", render(&setup, &results, elapsed_s));
    if let Some(path) = &args.out {
        println!("gains written to {}", path.display());
    }
    Ok(())
}

/// The queue's spec of tuning `kind` under `setup` (what `--target` submits).
fn spec_for(args: &TuneArgs, setup: &Setup, kind: ControllerKind) -> Result<pb::ExperimentSpec> {
    if !matches!(setup.sensor.as_str(), "ideal" | "hall") {
        bail!(
            "--sensor {}: a server's simulator has the ideal and hall sensors (tune here, without --target, for the others)",
            setup.sensor
        );
    }
    if setup.delay_periods != 0.0 {
        bail!("--delay-periods: the experiment spec has no control path delay (tune here, without --target)");
    }
    if args.torque_limit_nm.is_some() {
        bail!("--torque-limit-nm: a tuning job uses the model's own torque limits (tune here, without --target)");
    }
    let model = match ArmModel::preset(&setup.model) {
        Some(_) => pb::arm_model_spec::Source::Preset(setup.model.clone()),
        None => pb::arm_model_spec::Source::Toml(
            std::fs::read_to_string(&setup.model)
                .with_context(|| format!("--model {}", setup.model))?,
        ),
    };
    let sensor = if setup.sensor == "hall" {
        pb::SensorKind::Hall
    } else {
        pb::SensorKind::Ideal
    };
    let spec = pb::ExperimentSpec {
        name: format!(
            "torqued tune {} on {} ({} sensor, {} s runs, budget {}, seed {})",
            kind.label(),
            setup.case,
            setup.sensor,
            setup.duration_s,
            setup.settings.budget_runs,
            setup.settings.seed
        ),
        target: torqued::wire::arm_name::SIM_TARGET.into(),
        model: Some(pb::ArmModelSpec {
            source: Some(model),
        }),
        controllers: vec![pb::ControllerSpec {
            kind: torqued::experiment::kind(kind),
            gains: Some(pb::controller_spec::Gains::Preset(setup.start.clone())),
        }],
        case: Some(pb::CaseSpec {
            kind: Some(pb::case_spec::Kind::Preset(setup.case.clone())),
        }),
        duration_s: setup.duration_s,
        sim: Some(pb::SimSpec {
            sensor: sensor as i32,
            ..Default::default()
        }),
        tune: Some(pb::TuneSpec {
            budget: u32::try_from(setup.settings.budget_runs).context("--budget: too large")?,
            seed: setup.settings.seed,
            chattering_weight_mm_per_nm: Some(setup.objective.chattering_weight_mm_per_nm),
            sigma0: setup.settings.sigma0,
        }),
        ..Default::default()
    };
    // Checked here as the server will check it, so a bad flag is named before anything is sent.
    plan::plan(&spec).map_err(|e| anyhow::anyhow!("{e}"))?;
    Ok(spec)
}

/// `--target`: one job per controller on the server's queue, in turn; each result as a local
/// run would give it.
fn remote(
    url: &str,
    args: &TuneArgs,
    setup: &Setup,
    kinds: &[ControllerKind],
) -> Result<Vec<Tuned>> {
    let specs = kinds
        .iter()
        .map(|k| Ok((*k, spec_for(args, setup, *k)?)))
        .collect::<Result<Vec<_>>>()?;
    let cfg = super::experiment_cmd::ServerArgs::for_url(url).config()?;
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .context("starting the async runtime")?;
    rt.block_on(async {
        let mut c = torqued::client::experiments(&cfg)
            .await
            .with_context(|| format!("--target {url}"))?;
        let mut out = Vec::new();
        for (kind, spec) in specs {
            let e = super::experiment_cmd::submit(&mut c, spec.clone()).await?;
            eprintln!("torqued tune {}: submitted {} to {url}", kind.label(), e.id);
            let end = super::experiment_cmd::watch(&mut c, &e.id).await?;
            if end.state != pb::ExperimentState::Succeeded as i32 {
                bail!(
                    "{}: {} ({})",
                    e.id,
                    super::experiment_cmd::state_name(end.state),
                    end.reason
                );
            }
            let r = super::experiment_cmd::results(&mut c, &e.id).await?;
            out.push(tuned_of(kind, &spec, &end, &r)?);
        }
        Ok(out)
    })
}

/// A finished job's results as [`Tuned`].
fn tuned_of(
    kind: ControllerKind,
    spec: &pb::ExperimentSpec,
    end: &pb::Experiment,
    r: &pb::ExperimentResults,
) -> Result<Tuned> {
    let p = plan::plan(spec).map_err(|e| anyhow::anyhow!("{e}"))?;
    let t = p.tune.context("not a tuning job")?;
    let best = r.tuned.as_ref().context("the job has no tuned gains")?;
    let gains =
        torqued::wire::convert::gains(best.controller.as_ref().context("tuned.controller")?)
            .map_err(|e| anyhow::anyhow!("tuned.{e}"))?;
    let run = r
        .runs
        .iter()
        .find(|x| x.index == best.run_index)
        .context("the best run is not among the results")?;
    Ok(Tuned {
        kind,
        stability_warnings: Problem::stability_warnings(&gains)
            .iter()
            .map(ToString::to_string)
            .collect(),
        gains,
        objective: best.objective,
        figures: run.metrics.as_ref().map(torqued::experiment::metrics_of),
        index: best.run_index as usize,
        x: run.candidate.clone(),
        runs: r.runs.len(),
        shape: t.shape,
        settings: t.settings,
        stopped_early: (!end.reason.is_empty()).then(|| end.reason.clone()),
    })
}

fn command_line() -> String {
    let args: Vec<String> = std::env::args().skip(1).collect();
    format!("torqued {}", args.join(" "))
}

/// The gains in the proto's gain message shape: `{"dfontsm_sta": {"joints": [...]}}`.
pub fn gains_json(g: &ControllerGains) -> Value {
    let (names, rows) = g.table();
    let joints: Vec<Value> = rows
        .iter()
        .map(|r| {
            Value::Object(
                names
                    .iter()
                    .map(|n| n.to_string())
                    .zip(r.iter().map(|v| json!(v)))
                    .collect(),
            )
        })
        .collect();
    json!({ g.kind().id(): { "joints": joints } })
}

fn result_json(t: &Tuned) -> Value {
    let (rmse, chattering) = match &t.figures {
        Some(m) => (json!(m.terminal_rmse_mm), json!(m.chattering_nm)),
        None => (Value::Null, Value::Null),
    };
    json!({
        "controller": t.kind.id(),
        "gains": gains_json(&t.gains),
        "objective": t.objective,
        "terminal_rmse_mm": rmse,
        "chattering_nm": chattering,
        "runs": t.runs,
        "best_index": t.index,
        "population": t.shape.population,
        "generations": t.shape.generations,
        "stopped_early": t.stopped_early,
        "stability_warnings": t.stability_warnings,
    })
}

fn settings_json(s: &Setup) -> Value {
    json!({
        "case": s.case,
        "model": s.model,
        "sensor": s.sensor,
        "delay_periods": s.delay_periods,
        "duration_s": s.duration_s,
        "start": s.start,
        "budget": s.settings.budget_runs,
        "seed": s.settings.seed,
        "sigma0": s.settings.sigma0,
        "chattering_weight_mm_per_nm": s.objective.chattering_weight_mm_per_nm,
        "torque_limits_nm": s.objective.torque_limits_nm,
        "objective": "terminal RMSE distance (mm) + weight × mean chattering index (N·m) + 1000 × torque-limit excess",
    })
}

/// The TOML gains file: `[tuning]` (how they were obtained) and one `[[controllers]]` per
/// controller, which experiment specs take as they are.
pub fn gains_file(s: &Setup, results: &[Tuned], command: &str) -> String {
    let mut out = String::new();
    let _ = writeln!(
        out,
        "# Gains tuned by CMA-ES on the simulated arm; made by:"
    );
    let _ = writeln!(out, "#   {command}");
    let _ = writeln!(
        out,
        "# Objective: terminal RMSE distance (mm) + {} × mean chattering index (N·m) + 1000 × torque-limit excess.",
        s.objective.chattering_weight_mm_per_nm
    );
    let _ = writeln!(out, "[tuning]");
    let _ = writeln!(out, "case = \"{}\"", s.case);
    let _ = writeln!(out, "model = \"{}\"", s.model);
    let _ = writeln!(out, "sensor = \"{}\"", s.sensor);
    let _ = writeln!(out, "delay_periods = {:?}", s.delay_periods);
    let _ = writeln!(out, "duration_s = {:?}", s.duration_s);
    let _ = writeln!(out, "start = \"{}\"", s.start);
    let _ = writeln!(out, "budget = {}", s.settings.budget_runs);
    let _ = writeln!(out, "seed = {}", s.settings.seed);
    let _ = writeln!(
        out,
        "chattering_weight_mm_per_nm = {:?}",
        s.objective.chattering_weight_mm_per_nm
    );
    let limits: Vec<String> = s
        .objective
        .torque_limits_nm
        .iter()
        .map(|l| l.map_or("0.0".into(), |l| format!("{l:?}")))
        .collect();
    let _ = writeln!(
        out,
        "# 0: no limit on that joint.\ntorque_limits_nm = [{}]",
        limits.join(", ")
    );
    for t in results {
        let _ = writeln!(out, "\n[tuning.results.{}]", t.kind.id());
        let _ = writeln!(out, "objective = {:?}", t.objective);
        let _ = writeln!(out, "runs = {}", t.runs);
        if let Some(m) = &t.figures {
            let r = m.terminal_rmse_mm;
            let _ = writeln!(
                out,
                "terminal_rmse_mm = [{:?}, {:?}, {:?}, {:?}]",
                r.x, r.y, r.z, r.distance
            );
        }
    }
    for t in results {
        let _ = writeln!(
            out,
            "\n[[controllers]]\nkind = \"{}\"\njoints = [",
            t.kind.id()
        );
        let (names, values) = t.gains.table();
        let rows: Vec<String> = values
            .iter()
            .map(|r| {
                let cells: Vec<String> = names
                    .iter()
                    .zip(r)
                    .map(|(n, v)| format!("{n} = {v:?}"))
                    .collect();
                format!("  {{ {} }}", cells.join(", "))
            })
            .collect();
        let _ = writeln!(out, "{}\n]", rows.join(",\n"));
    }
    out
}

fn render(s: &Setup, results: &[Tuned], elapsed_s: f64) -> String {
    let mut out = String::new();
    let _ = writeln!(
        out,
        "torqued tune: case {}, model {}, sensor {}, delay {} periods, {} s per run; budget {} runs, seed {}, start {} ({elapsed_s:.1} s wall)",
        s.case, s.model, s.sensor, s.delay_periods, s.duration_s, s.settings.budget_runs, s.settings.seed, s.start
    );
    let _ = writeln!(
        out,
        "objective: terminal RMSE distance (mm) + {} × mean chattering index (N·m) + 1000 × torque-limit excess\n",
        s.objective.chattering_weight_mm_per_nm
    );
    for t in results {
        let _ = writeln!(
            out,
            "{}: objective {:.4} after {} runs ({} generations of {}){}",
            t.kind.label(),
            t.objective,
            t.runs,
            t.runs / t.shape.population.max(1),
            t.shape.population,
            t.stopped_early
                .as_ref()
                .map_or(String::new(), |r| format!(", CMA-ES stopped early: {r}"))
        );
        if let Some(m) = &t.figures {
            let r = m.terminal_rmse_mm;
            let _ = writeln!(
                out,
                "  terminal RMSE (mm): x {:.4}, y {:.4}, z {:.4}, distance {:.4}",
                r.x, r.y, r.z, r.distance
            );
            let _ = writeln!(
                out,
                "  chattering |τ|max (N·m): {}",
                m.chattering_nm
                    .iter()
                    .map(|c| format!("{c:.4}"))
                    .collect::<Vec<_>>()
                    .join(", ")
            );
        }
        let names = torqued::tuning::searched_gains(t.kind);
        let start = ControllerGains::preset(t.kind, &s.start);
        for j in 0..t.gains.dof() {
            let vals = searched_values(&t.gains, j);
            let from = start.as_ref().map(|g| searched_values(g, j));
            let cells: Vec<String> = names
                .iter()
                .enumerate()
                .map(|(i, n)| match &from {
                    Some(f) => format!("{n} = {:.4} (start {})", vals[i], f[i]),
                    None => format!("{n} = {:.4}", vals[i]),
                })
                .collect();
            let _ = writeln!(out, "  joint {}: {}", j + 1, cells.join(", "));
        }
        for w in &t.stability_warnings {
            let _ = writeln!(out, "  Section 4: {w}");
        }
        if t.stability_warnings.is_empty() && t.kind != ControllerKind::Fontsm {
            let _ = writeln!(
                out,
                "  Section 4: the sufficient stability condition holds on every joint"
            );
        }
        out.push('\n');
    }
    out
}

fn searched_values(g: &ControllerGains, j: usize) -> [f64; 3] {
    match g {
        ControllerGains::Fontsm(v) => [v[j].k, v[j].k1, v[j].k2],
        ControllerGains::FontsmSta(v) => [v[j].k, v[j].rho1, v[j].rho3],
        ControllerGains::DfontsmSta(v) => [v[j].k0, v[j].rho1, v[j].rho3],
    }
}

/// A gains file read back: how the gains were tuned, and the gains.
#[derive(Debug, Clone)]
pub struct GainsFile {
    pub setup: Setup,
    pub gains: Vec<ControllerGains>,
    /// The objective each controller's tuning reported, by kind id.
    pub reported: Vec<(String, f64)>,
}

/// The committed result of `torqued tune --controller all` (see README, *Tuning*), built in so
/// `reproduce --gains tuned` and `demo` work from any directory.
pub const COMMITTED: &str = include_str!("../../examples/tuned-gains.toml");
pub const COMMITTED_PATH: &str = "examples/tuned-gains.toml";

#[derive(serde::Deserialize)]
struct Header {
    tuning: HeaderTuning,
}

#[derive(serde::Deserialize)]
struct HeaderTuning {
    case: String,
    model: String,
    sensor: String,
    delay_periods: f64,
    duration_s: f64,
    start: String,
    budget: usize,
    seed: u64,
    chattering_weight_mm_per_nm: f64,
    torque_limits_nm: Vec<f64>,
    #[serde(default)]
    results: std::collections::BTreeMap<String, HeaderResult>,
}

#[derive(serde::Deserialize)]
struct HeaderResult {
    objective: f64,
}

/// Parses a gains file (`path` names it in errors).
pub fn parse_gains_file(text: &str, path: &Path) -> Result<GainsFile> {
    let shown = path.display();
    let h: Header = toml::from_str(text).map_err(|e| {
        let line = e
            .span()
            .map_or(1, |s| torqued::model_file::line_of(text, s.start));
        anyhow::anyhow!("{shown}:{line}: {}", e.message())
    })?;
    let specs = torqued::experiment::spec_file::parse_controllers(text, path)?;
    let gains = specs
        .iter()
        .enumerate()
        .map(|(i, c)| {
            torqued::wire::convert::gains(c)
                .map_err(|e| anyhow::anyhow!("{shown}: controllers[{i}]: {e}"))
        })
        .collect::<Result<Vec<_>>>()?;
    let t = h.tuning;
    Ok(GainsFile {
        setup: Setup {
            case: t.case,
            model: t.model,
            sensor: t.sensor,
            delay_periods: t.delay_periods,
            duration_s: t.duration_s,
            start: t.start,
            settings: Settings {
                budget_runs: t.budget,
                seed: t.seed,
                ..Settings::default()
            },
            objective: Objective {
                chattering_weight_mm_per_nm: t.chattering_weight_mm_per_nm,
                torque_limits_nm: t
                    .torque_limits_nm
                    .iter()
                    .map(|l| (*l > 0.0).then_some(*l))
                    .collect(),
            },
        },
        gains,
        reported: t
            .results
            .into_iter()
            .map(|(k, r)| (k, r.objective))
            .collect(),
    })
}

/// The gains file at `path`, or the committed one.
pub fn load_gains_file(path: Option<&Path>) -> Result<GainsFile> {
    match path {
        Some(p) => {
            let text = std::fs::read_to_string(p)
                .with_context(|| format!("--tuned-file {}: cannot read", p.display()))?;
            parse_gains_file(&text, p)
        }
        None => parse_gains_file(COMMITTED, Path::new(COMMITTED_PATH)),
    }
}

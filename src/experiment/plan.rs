//! An [`pb::ExperimentSpec`] checked and turned into what the runner needs: the model, the
//! controllers with their gains, the closed-loop configuration and the list of runs. Every error
//! names the field (`spec.controllers[1].gains: …`); a spec that passes here runs.

use crate::closed_loop::ClosedLoopConfig;
use crate::control::{ControllerConfig, ControllerGains, ControllerKind};
use crate::linalg::JointArray;
use crate::model::{ArmModel, ModelScaling, MAX_JOINTS};
use crate::sim::{Disturbance, HallConfig, SensorModel};
use crate::trajectory::Case;
use crate::tune;
use crate::tuning::{self, Objective, Problem};
use crate::wire::arm_name::{check_arm_name, SIM_TARGET};
use crate::wire::convert::{self, FieldError};
use crate::wire::proto::v1 as pb;

/// The largest budget of a tuning job (runs).
pub const MAX_TUNE_BUDGET: u32 = 10_000;

/// The most controllers one experiment compares.
pub const MAX_CONTROLLERS: usize = 8;
/// The most repetitions per controller.
pub const MAX_REPETITIONS: u32 = 20;
/// The most control periods one run may simulate (a run's recording is held in memory).
pub const MAX_STEPS_PER_RUN: f64 = 200_000.0;
/// The priorities `Submit` accepts (higher runs first; 0 is the default).
pub const MIN_PRIORITY: i32 = -100;
pub const MAX_PRIORITY: i32 = 100;

/// A field of the spec and what is wrong with it.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{field}: {reason}")]
pub struct SpecError {
    /// A path such as `spec.controllers[1].gains`.
    pub field: String,
    pub reason: String,
}

fn err(field: impl Into<String>, reason: impl Into<String>) -> SpecError {
    SpecError {
        field: field.into(),
        reason: reason.into(),
    }
}

/// A `convert` error (`controller.gains…`) under another path (`spec.controllers[1].`).
fn rebase(e: FieldError, from: &str, to: &str) -> SpecError {
    let rest = e.field.strip_prefix(from).unwrap_or(&e.field);
    err(format!("{to}{rest}"), e.reason)
}

/// One controller of the comparison.
#[derive(Debug, Clone)]
pub struct ControllerPlan {
    pub kind: ControllerKind,
    pub config: ControllerConfig,
}

/// One run: a controller, once.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RunPlan {
    pub index: u32,
    pub controller: u32,
    pub repetition: u32,
}

/// Where an experiment runs.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Target {
    /// The simulated arm, in the server's workers.
    Sim,
    /// A real arm, through its edge agent (`AgentService`), by name.
    Arm(String),
}

/// A checked tuning job (`spec.tune`): what every worker rebuilds the optimiser from.
#[derive(Debug, Clone)]
pub struct TunePlan {
    pub settings: tune::Settings,
    pub shape: tune::Shape,
    /// The controller's gains are `problem.start`; the case, sensor, mismatch and disturbance
    /// those of the spec.
    pub problem: Problem,
}

/// A checked experiment.
#[derive(Debug, Clone)]
pub struct Plan {
    pub target: Target,
    pub model: ArmModel,
    pub controllers: Vec<ControllerPlan>,
    pub closed_loop: ClosedLoopConfig,
    pub repetitions: u32,
    /// A comparison's runs (empty for a tuning job: its candidates are its runs).
    pub runs: Vec<RunPlan>,
    pub tune: Option<TunePlan>,
}

impl Plan {
    /// Runs in all: a comparison's, or a tuning job's budget in whole generations.
    pub fn runs_total(&self) -> usize {
        self.tune
            .as_ref()
            .map_or(self.runs.len(), |t| t.shape.runs())
    }
}

/// Checks `spec`; the plan of its runs.
pub fn plan(spec: &pb::ExperimentSpec) -> Result<Plan, SpecError> {
    if spec.name.trim().is_empty() {
        return Err(err("spec.name", "required"));
    }
    if spec.name.len() > 200 {
        return Err(err("spec.name", "longer than 200 bytes"));
    }
    let target = match spec.target.as_str() {
        SIM_TARGET => Target::Sim,
        "" => {
            return Err(err(
                "spec.target",
                "required: \"sim\" or the name of an arm served by an edge agent",
            ))
        }
        arm => {
            check_arm_name(arm).map_err(|reason| err("spec.target", reason))?;
            if spec.sim.is_some() {
                return Err(err(
                    "spec.sim",
                    format!("applies to target \"sim\" only; '{arm}' is a real arm (its own sensors, dynamics and disturbances)"),
                ));
            }
            Target::Arm(arm.to_string())
        }
    };
    let model = match &spec.model {
        None => ArmModel::preset("paper-arm").ok_or_else(|| err("spec.model", "no paper-arm"))?,
        Some(m) => convert::model(Some(m)).map_err(|e| rebase(e, "model", "spec.model"))?,
    };
    let n = model.dof();
    let period_s = if spec.control_period_s == 0.0 {
        1e-3
    } else {
        spec.control_period_s
    };
    if !(period_s.is_finite() && period_s > 0.0 && period_s <= 0.1) {
        return Err(err(
            "spec.control_period_s",
            format!("must be in (0, 0.1] s, got {period_s}"),
        ));
    }
    if spec.controllers.is_empty() {
        return Err(err("spec.controllers", "at least one controller"));
    }
    if spec.controllers.len() > MAX_CONTROLLERS {
        return Err(err(
            "spec.controllers",
            format!(
                "at most {MAX_CONTROLLERS} controllers, got {}",
                spec.controllers.len()
            ),
        ));
    }
    let mut controllers = Vec::with_capacity(spec.controllers.len());
    for (i, c) in spec.controllers.iter().enumerate() {
        let at = format!("spec.controllers[{i}].");
        let gains: ControllerGains =
            convert::gains(c).map_err(|e| rebase(e, "controller.", &at))?;
        gains
            .validate(n)
            .map_err(|e| err(format!("{at}{}", e.field), e.reason))?;
        controllers.push(ControllerPlan {
            kind: gains.kind(),
            config: ControllerConfig::new(gains, period_s),
        });
    }
    let mut case = case(spec.case.as_ref(), n)?;
    if spec.duration_s != 0.0 {
        if !(spec.duration_s.is_finite() && spec.duration_s > 0.0) {
            return Err(err(
                "spec.duration_s",
                format!(
                    "must be > 0 s (or 0 for the case's own), got {}",
                    spec.duration_s
                ),
            ));
        }
        case.duration_s = spec.duration_s;
    }
    if case.duration_s / period_s > MAX_STEPS_PER_RUN {
        return Err(err(
            "spec.duration_s",
            format!(
                "{} s at {period_s} s per step is more than {MAX_STEPS_PER_RUN} steps per run",
                case.duration_s
            ),
        ));
    }
    let sim = spec.sim.clone().unwrap_or_default();
    let sensor = match pb::SensorKind::try_from(sim.sensor) {
        Ok(pb::SensorKind::Unspecified | pb::SensorKind::Ideal) => SensorModel::Ideal,
        Ok(pb::SensorKind::Hall) => SensorModel::Hall(HallConfig::default()),
        Err(_) => {
            return Err(err(
                "spec.sim.sensor",
                format!("unknown value {}", sim.sensor),
            ))
        }
    };
    let mut closed_loop = ClosedLoopConfig::new(case, sensor);
    closed_loop.plant.control_period_s = period_s;
    closed_loop.mismatch = mismatch(sim.mismatch.as_ref())?;
    model
        .scaled(&closed_loop.mismatch)
        .map_err(|e| err(format!("spec.sim.mismatch.{}", e.field), e.reason))?;
    closed_loop.disturbance = disturbance(sim.disturbance.as_ref(), n)?;
    let repetitions = if spec.repetitions == 0 {
        1
    } else {
        spec.repetitions
    };
    if repetitions > MAX_REPETITIONS {
        return Err(err(
            "spec.repetitions",
            format!("at most {MAX_REPETITIONS}, got {repetitions}"),
        ));
    }
    if spec.not_before_unix_ms < 0 {
        return Err(err(
            "spec.not_before_unix_ms",
            "must be ≥ 0 (0: as soon as possible)",
        ));
    }
    let tune = match &spec.tune {
        None => None,
        Some(t) => Some(tune_plan(
            t,
            spec,
            &target,
            &model,
            &controllers,
            &closed_loop,
        )?),
    };
    let mut runs = Vec::new();
    // A tuning job's runs are its candidates, asked of the optimiser as it goes.
    let compared = if tune.is_some() {
        0
    } else {
        controllers.len() as u32
    };
    for c in 0..compared {
        for r in 0..repetitions {
            runs.push(RunPlan {
                index: runs.len() as u32,
                controller: c,
                repetition: r,
            });
        }
    }
    Ok(Plan {
        target,
        model,
        controllers,
        closed_loop,
        repetitions,
        runs,
        tune,
    })
}

fn tune_plan(
    t: &pb::TuneSpec,
    spec: &pb::ExperimentSpec,
    target: &Target,
    model: &ArmModel,
    controllers: &[ControllerPlan],
    closed_loop: &ClosedLoopConfig,
) -> Result<TunePlan, SpecError> {
    if *target != Target::Sim {
        return Err(err(
            "spec.target",
            "a tuning job (spec.tune) runs on \"sim\" only",
        ));
    }
    if controllers.len() != 1 {
        return Err(err(
            "spec.controllers",
            format!(
                "a tuning job tunes exactly one controller (its gains are the start point), got {}",
                controllers.len()
            ),
        ));
    }
    if spec.repetitions > 1 {
        return Err(err(
            "spec.repetitions",
            format!(
                "a tuning job runs each candidate once (0 or 1), got {}",
                spec.repetitions
            ),
        ));
    }
    if t.budget == 0 || t.budget > MAX_TUNE_BUDGET {
        return Err(err(
            "spec.tune.budget",
            format!("must be 1 to {MAX_TUNE_BUDGET} runs, got {}", t.budget),
        ));
    }
    let sigma0 = if t.sigma0 == 0.0 { 1.0 } else { t.sigma0 };
    if !(sigma0.is_finite() && sigma0 > 0.0) {
        return Err(err(
            "spec.tune.sigma0",
            format!("must be a finite number > 0 (0: 1), got {sigma0}"),
        ));
    }
    let mut objective = Objective::for_model(model);
    if let Some(w) = t.chattering_weight_mm_per_nm {
        if !(w.is_finite() && w >= 0.0) {
            return Err(err(
                "spec.tune.chattering_weight_mm_per_nm",
                format!("must be a finite number ≥ 0, got {w}"),
            ));
        }
        objective.chattering_weight_mm_per_nm = w;
    }
    let settings = tune::Settings {
        budget_runs: t.budget as usize,
        seed: t.seed,
        sigma0,
    };
    let start = controllers[0].config.gains.clone();
    let shape = tune::shape(tuning::dimension(&start), &settings).map_err(|e| match e {
        tune::TuneError::Budget { budget, population } => err(
            "spec.tune.budget",
            format!("{budget} runs is less than one generation of {population} candidates"),
        ),
        other => err("spec.tune", other.to_string()),
    })?;
    Ok(TunePlan {
        settings,
        shape,
        problem: Problem {
            model: model.clone(),
            start,
            closed_loop: closed_loop.clone(),
            objective,
        },
    })
}

fn case(spec: Option<&pb::CaseSpec>, n: usize) -> Result<Case, SpecError> {
    use pb::case_spec::Kind;
    match spec.and_then(|c| c.kind.as_ref()) {
        None => Err(err(
            "spec.case",
            format!(
                "required: a preset ({}) or a custom case",
                Case::PRESETS.join(", ")
            ),
        )),
        Some(Kind::Preset(name)) => {
            let case = Case::preset(name).ok_or_else(|| {
                err(
                    "spec.case.preset",
                    format!("unknown case '{name}' ({})", Case::PRESETS.join(", ")),
                )
            })?;
            if case.initial_q_rad.len() != n {
                return Err(err(
                    "spec.case.preset",
                    format!("'{name}' is for 4 joints, the model has {n}"),
                ));
            }
            Ok(case)
        }
        Some(Kind::Custom(c)) => {
            let trajectory =
                convert::trajectory(c.trajectory.as_ref(), "spec.case.custom.trajectory")
                    .map_err(|e| rebase(e, "", ""))?;
            if trajectory.dof() != n {
                return Err(err(
                    "spec.case.custom.trajectory",
                    format!("for {} joints, the model has {n}", trajectory.dof()),
                ));
            }
            if c.initial_q_rad.len() != n {
                return Err(err(
                    "spec.case.custom.initial_q_rad",
                    format!("expected {n} values, got {}", c.initial_q_rad.len()),
                ));
            }
            if let Some(j) = c.initial_q_rad.iter().position(|v| !v.is_finite()) {
                return Err(err(
                    format!("spec.case.custom.initial_q_rad[{j}]"),
                    "must be finite",
                ));
            }
            if !(c.duration_s.is_finite() && c.duration_s > 0.0) {
                return Err(err(
                    "spec.case.custom.duration_s",
                    format!("must be > 0 s, got {}", c.duration_s),
                ));
            }
            Ok(Case {
                name: "custom",
                trajectory,
                initial_q_rad: c.initial_q_rad.clone(),
                duration_s: c.duration_s,
            })
        }
    }
}

fn mismatch(m: Option<&pb::ModelMismatch>) -> Result<ModelScaling, SpecError> {
    let Some(m) = m else {
        return Ok(ModelScaling::default());
    };
    let factor = |v: f64, name: &str| {
        let v = if v == 0.0 { 1.0 } else { v };
        if v.is_finite() && v > 0.0 && v <= 10.0 {
            Ok(v)
        } else {
            Err(err(
                format!("spec.sim.mismatch.{name}"),
                format!("a scale factor in (0, 10] (0 means 1), got {v}"),
            ))
        }
    };
    Ok(ModelScaling {
        mass: factor(m.mass, "mass")?,
        inertia: factor(m.inertia, "inertia")?,
        friction: factor(m.friction, "friction")?,
    })
}

fn joint_values(v: &[f64], n: usize, field: &str) -> Result<JointArray, SpecError> {
    if v.len() != n {
        return Err(err(field, format!("expected {n} values, got {}", v.len())));
    }
    let mut out = [0.0; MAX_JOINTS];
    for (j, x) in v.iter().enumerate() {
        if !x.is_finite() {
            return Err(err(format!("{field}[{j}]"), "must be finite"));
        }
        out[j] = *x;
    }
    Ok(out)
}

fn disturbance(d: Option<&pb::Disturbance>, n: usize) -> Result<Disturbance, SpecError> {
    use pb::disturbance::Kind;
    match d.and_then(|d| d.kind.as_ref()) {
        None => Ok(Disturbance::None),
        Some(Kind::Step(s)) => {
            if !(s.start_s.is_finite() && s.start_s >= 0.0) {
                return Err(err(
                    "spec.sim.disturbance.step.start_s",
                    format!("must be ≥ 0 s, got {}", s.start_s),
                ));
            }
            Ok(Disturbance::Step {
                start_s: s.start_s,
                torque_nm: joint_values(&s.torque_nm, n, "spec.sim.disturbance.step.torque_nm")?,
            })
        }
        Some(Kind::Sine(s)) => {
            if !(s.frequency_hz.is_finite() && s.frequency_hz > 0.0) {
                return Err(err(
                    "spec.sim.disturbance.sine.frequency_hz",
                    format!("must be > 0 Hz, got {}", s.frequency_hz),
                ));
            }
            Ok(Disturbance::Sine {
                amplitude_nm: joint_values(
                    &s.amplitude_nm,
                    n,
                    "spec.sim.disturbance.sine.amplitude_nm",
                )?,
                frequency_hz: s.frequency_hz,
            })
        }
    }
}

/// The paper's comparison: the three controllers with a gain preset (`paper-sim`: Tables 5–6,
/// `paper-experiment`: Tables 10–11) on `paper-benchmark`, hall sensors (what `torqued demo`
/// submits, with the experiment gains: the paper's hall-sensor runs used those).
pub fn paper_comparison(gains: &str, duration_s: f64) -> pb::ExperimentSpec {
    let controllers = ControllerKind::ALL
        .into_iter()
        .map(|k| pb::ControllerSpec {
            kind: convert::kind_to_proto(k) as i32,
            gains: Some(pb::controller_spec::Gains::Preset(gains.into())),
        })
        .collect();
    pb::ExperimentSpec {
        name: format!("paper comparison ({gains} gains, hall sensors)"),
        target: SIM_TARGET.into(),
        model: Some(pb::ArmModelSpec {
            source: Some(pb::arm_model_spec::Source::Preset("paper-arm".into())),
        }),
        controllers,
        case: Some(pb::CaseSpec {
            kind: Some(pb::case_spec::Kind::Preset("paper-benchmark".into())),
        }),
        duration_s,
        sim: Some(pb::SimSpec {
            sensor: pb::SensorKind::Hall as i32,
            ..Default::default()
        }),
        repetitions: 1,
        ..Default::default()
    }
}

/// A tuning job: `kind` from its `start` gain preset on `paper-benchmark` with hall sensors (as
/// `torqued tune` runs it), `budget` runs, `seed`; `duration_s` 0: the case's 10 s.
pub fn tuning_job(
    kind: ControllerKind,
    start: &str,
    budget: u32,
    seed: u64,
    duration_s: f64,
) -> pb::ExperimentSpec {
    let mut spec = paper_comparison(start, duration_s);
    spec.name = format!(
        "tune {} from {start} gains (budget {budget}, seed {seed})",
        kind.label()
    );
    spec.controllers
        .retain(|c| c.kind == convert::kind_to_proto(kind) as i32);
    spec.tune = Some(pb::TuneSpec {
        budget,
        seed,
        chattering_weight_mm_per_nm: None,
        sigma0: 0.0,
    });
    spec
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_tuning_job_plans_whole_generations_and_errors_name_the_field() {
        let spec = tuning_job(ControllerKind::DfontsmSta, "paper-sim", 25, 3, 0.5);
        let p = plan(&spec).unwrap();
        let t = p.tune.as_ref().unwrap();
        assert_eq!((t.shape.population, t.shape.generations), (11, 2));
        assert_eq!(p.runs_total(), 22);
        assert!(p.runs.is_empty());
        assert_eq!(t.settings.sigma0, 1.0);
        assert_eq!(t.problem.objective.chattering_weight_mm_per_nm, 1.0);
        let bad = |f: &dyn Fn(&mut pb::ExperimentSpec)| {
            let mut s = spec.clone();
            f(&mut s);
            plan(&s).unwrap_err().to_string()
        };
        assert!(bad(&|s| s.tune.as_mut().unwrap().budget = 0).starts_with("spec.tune.budget: "));
        assert!(bad(&|s| s.tune.as_mut().unwrap().budget = 5)
            .starts_with("spec.tune.budget: 5 runs is less than one generation of 11"));
        assert!(bad(&|s| s.tune.as_mut().unwrap().sigma0 = -1.0).starts_with("spec.tune.sigma0: "));
        assert!(
            bad(&|s| s.tune.as_mut().unwrap().chattering_weight_mm_per_nm = Some(f64::NAN))
                .starts_with("spec.tune.chattering_weight_mm_per_nm: ")
        );
        assert!(bad(&|s| s.controllers.push(s.controllers[0].clone()))
            .starts_with("spec.controllers: a tuning job tunes exactly one controller"));
        assert!(bad(&|s| s.repetitions = 2).starts_with("spec.repetitions: "));
        assert!(bad(&|s| {
            s.target = "arm-1".into();
            s.sim = None;
        })
        .starts_with("spec.target: a tuning job (spec.tune) runs on \"sim\" only"));
    }

    #[test]
    fn the_paper_comparison_plans_three_runs() {
        let p = plan(&paper_comparison("paper-sim", 0.0)).unwrap();
        assert_eq!(p.runs.len(), 3);
        assert_eq!(p.closed_loop.case.duration_s, 10.0);
        assert_eq!(p.controllers[0].kind, ControllerKind::DfontsmSta);
        assert_eq!(p.closed_loop.sensor.name(), "hall");
    }

    #[test]
    fn an_arm_target_plans_like_sim() {
        let mut s = paper_comparison("paper-experiment", 2.0);
        s.target = "lab-arm_1".into();
        s.sim = None;
        let p = plan(&s).unwrap();
        assert_eq!(p.target, Target::Arm("lab-arm_1".into()));
        assert_eq!(p.runs.len(), 3);
        assert_eq!(p.closed_loop.case.duration_s, 2.0);
    }

    #[test]
    fn errors_name_the_field() {
        let bad = |f: &dyn Fn(&mut pb::ExperimentSpec)| {
            let mut s = paper_comparison("paper-sim", 1.0);
            f(&mut s);
            plan(&s).unwrap_err().to_string()
        };
        assert_eq!(bad(&|s| s.name.clear()), "spec.name: required");
        // An arm's spec has no simulator settings; its name is checked.
        assert!(bad(&|s| s.target = "arm-1".into()).starts_with("spec.sim: applies to target"));
        assert!(bad(&|s| {
            s.target = "arm 1".into();
            s.sim = None;
        })
        .starts_with("spec.target: 'arm 1': ' ' is not one of"));
        assert!(bad(&|s| s.target.clear()).starts_with("spec.target: required"));
        assert!(bad(&|s| s.controllers[1].kind = 9).starts_with("spec.controllers[1].kind: "));
        assert!(bad(&|s| {
            s.controllers[2].gains = Some(pb::controller_spec::Gains::Preset("x".into()))
        })
        .starts_with("spec.controllers[2].preset: unknown preset 'x'"));
        assert!(bad(&|s| s.case = None).starts_with("spec.case: required"));
        assert!(bad(&|s| s.duration_s = -1.0).starts_with("spec.duration_s: "));
        assert!(bad(&|s| s.duration_s = 1e6).contains("steps per run"));
        assert!(bad(&|s| s.repetitions = 21).starts_with("spec.repetitions: at most 20"));
        assert!(bad(&|s| {
            s.sim.as_mut().unwrap().mismatch = Some(pb::ModelMismatch {
                mass: -1.0,
                ..Default::default()
            })
        })
        .starts_with("spec.sim.mismatch.mass: "));
        assert!(bad(&|s| {
            s.sim.as_mut().unwrap().disturbance = Some(pb::Disturbance {
                kind: Some(pb::disturbance::Kind::Step(pb::StepDisturbance {
                    start_s: 0.0,
                    torque_nm: vec![1.0],
                })),
            })
        })
        .starts_with("spec.sim.disturbance.step.torque_nm: expected 4 values, got 1"));
    }
}

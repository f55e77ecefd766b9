//! Robustness maps: the controllers on one case over a grid of one or two parameters
//! (control path delay, model mismatch, hall resolution, drive increments, control period,
//! disturbance amplitude),
//! with the paper's figures of merit at every point.
//!
//! Shaped so that the gains are an input: [`run`] takes any `&[ControllerGains]` (the paper's
//! presets, or what a tuner found) and does not care where they came from. Each cell (one grid
//! point × one controller) is an independent [`closed_loop::run`] followed by
//! [`figures::compute`]: [`Sweep::run_cell`] computes one from its index alone, so a caller at
//! the edge may spread the cells over threads and still get the result [`run`] gives (the core
//! itself starts no thread). A point's configuration is the base configuration with the
//! parameters' values written into it, nothing else; at a parameter's identity value (delay 0,
//! mismatch 0 %, the base period, the base resolution or increments, amplitude 0) a cell is
//! exactly the plain closed-loop run.
//!
//! A run that cannot be set up at one point, or whose state becomes non-finite, is recorded in
//! its cell ([`Outcome::Failed`], [`Outcome::Diverged`]); only a sweep that is wrong as a whole
//! (a bad range, gains that do not fit the arm, a sensor the arm cannot have) is refused, before
//! anything runs. Whatever the metrics are, they are reported as computed.

use thiserror::Error;

use crate::closed_loop::{self, ClosedLoopConfig};
use crate::control::{Controller, ControllerConfig, ControllerGains, ControllerKind, GainError};
use crate::figures::{self, Figures, FiguresConfig};
use crate::model::{ArmModel, MAX_JOINTS};
use crate::sim::{
    Disturbance, Plant, PlantConfig, Sensor, SensorModel, SimError, MAX_DELAY_PERIODS,
};

/// The most grid points a sweep may have (each is one run per controller; at ≈ 0.3 s of wall
/// time per 10 s run this is hours already).
pub const MAX_GRID_POINTS: usize = 2500;

/// The frequency of the sine disturbance when [`Param::DisturbanceNm`] is swept and the
/// configuration does not say otherwise: 1 Hz, four times the benchmark's 0.25 Hz reference, so
/// it is not in phase with the motion.
pub const DEFAULT_DISTURBANCE_FREQUENCY_HZ: f64 = 1.0;

/// A parameter a sweep can vary.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Param {
    /// Samples → torque applied, in control periods, whole or fractional
    /// ([`PlantConfig::control_delay_periods`]).
    DelayPeriods,
    /// The true plant's masses and inertias (armatures included) are the nominal model's ×
    /// (1 + pct / 100); friction is left as it is.
    MismatchPct,
    /// The `hall` sensor's joint resolution (needs `sensor: hall`).
    HallResolutionDeg,
    /// Position increments per motor turn on every joint's drivetrain, the `drive` sensors'
    /// resolution 2π / (increments × gear) (needs `sensor: drive` or `drive-rpm`). The
    /// controller's nominal model gets the same value; it does not use it.
    DriveIncrements,
    /// The control period of controller and plant; the plant's RK4 sub-step stays at most the
    /// base configuration's.
    PeriodMs,
    /// The amplitude of a sine disturbance torque on every joint
    /// ([`SweepConfig::disturbance_frequency_hz`]).
    DisturbanceNm,
}

impl Param {
    pub const ALL: [Param; 6] = [
        Param::DelayPeriods,
        Param::MismatchPct,
        Param::HallResolutionDeg,
        Param::DriveIncrements,
        Param::PeriodMs,
        Param::DisturbanceNm,
    ];

    /// The name on the command line and in files: `delay-periods`, `mismatch-pct`, …
    pub fn name(&self) -> &'static str {
        match self {
            Param::DelayPeriods => "delay-periods",
            Param::MismatchPct => "mismatch-pct",
            Param::HallResolutionDeg => "hall-resolution-deg",
            Param::DriveIncrements => "drive-increments",
            Param::PeriodMs => "period-ms",
            Param::DisturbanceNm => "disturbance-nm",
        }
    }

    /// The column name in a CSV (`delay_periods`, …).
    pub fn column(&self) -> String {
        self.name().replace('-', "_")
    }

    /// For axes and captions.
    pub fn description(&self) -> &'static str {
        match self {
            Param::DelayPeriods => "control path delay (periods)",
            Param::MismatchPct => "mass and inertia mismatch (%)",
            Param::HallResolutionDeg => "hall resolution (°)",
            Param::DriveIncrements => "drive increments per motor turn",
            Param::PeriodMs => "control period (ms)",
            Param::DisturbanceNm => "sine disturbance amplitude (N·m)",
        }
    }

    pub fn by_name(name: &str) -> Option<Param> {
        Self::ALL.into_iter().find(|p| p.name() == name)
    }

    /// Why `v` is not a value of this parameter, if it is not.
    fn check(&self, v: f64) -> Result<(), String> {
        let ok = v.is_finite()
            && match self {
                Param::DelayPeriods => (0.0..=MAX_DELAY_PERIODS as f64).contains(&v),
                Param::MismatchPct => v > -100.0,
                Param::HallResolutionDeg => v >= 0.0,
                Param::DriveIncrements => v >= 1.0,
                Param::PeriodMs => v > 0.0 && v <= MAX_PERIOD_MS,
                Param::DisturbanceNm => v >= 0.0,
            };
        if ok {
            return Ok(());
        }
        let range = match self {
            Param::DelayPeriods => format!("in [0, {MAX_DELAY_PERIODS}]"),
            Param::MismatchPct => "> -100".into(),
            Param::HallResolutionDeg | Param::DisturbanceNm => "≥ 0".into(),
            Param::DriveIncrements => "≥ 1".into(),
            Param::PeriodMs => format!("in (0, {MAX_PERIOD_MS}]"),
        };
        Err(format!("{} must be {range}, got {v}", self.name()))
    }
}

/// The longest control period a sweep takes: the chattering index's window t_p (20 ms).
const MAX_PERIOD_MS: f64 = 20.0;

/// One axis of the grid: a parameter and its values, in order.
#[derive(Debug, Clone, PartialEq)]
pub struct Axis {
    pub param: Param,
    pub values: Vec<f64>,
}

impl Axis {
    /// An axis with the given values, each checked against the parameter.
    pub fn new(param: Param, values: Vec<f64>) -> Result<Axis, SweepError> {
        let spec = || param.name().to_string();
        if values.is_empty() {
            return Err(SweepError::axis(spec(), "no values"));
        }
        if values.len() > MAX_GRID_POINTS {
            return Err(SweepError::axis(
                spec(),
                format!("{} values, at most {MAX_GRID_POINTS}", values.len()),
            ));
        }
        for v in &values {
            param.check(*v).map_err(|r| SweepError::axis(spec(), r))?;
        }
        Ok(Axis { param, values })
    }

    /// `NAME=START:STOP:STEP` (START, START + STEP, … up to STOP inclusive) or `NAME=V1,V2,…`.
    pub fn parse(spec: &str) -> Result<Axis, SweepError> {
        let err = |reason: String| SweepError::axis(spec.to_string(), reason);
        let names = || {
            Param::ALL
                .iter()
                .map(Param::name)
                .collect::<Vec<_>>()
                .join(", ")
        };
        let Some((name, range)) = spec.split_once('=') else {
            return Err(err(format!(
                "expected NAME=START:STOP:STEP or NAME=V1,V2,… (NAME one of {})",
                names()
            )));
        };
        let param = Param::by_name(name.trim())
            .ok_or_else(|| err(format!("unknown parameter '{name}' (one of {})", names())))?;
        let number = |what: &str, s: &str| {
            s.trim()
                .parse::<f64>()
                .ok()
                .filter(|v| v.is_finite())
                .ok_or_else(|| err(format!("{what}: not a finite number: '{s}'")))
        };
        let values = if range.contains(':') {
            let parts: Vec<&str> = range.split(':').collect();
            let [start, stop, step] = parts[..] else {
                return Err(err(format!(
                    "expected START:STOP:STEP, got {} parts",
                    parts.len()
                )));
            };
            let (start, stop, step) = (
                number("START", start)?,
                number("STOP", stop)?,
                number("STEP", step)?,
            );
            if step <= 0.0 {
                return Err(err(format!("STEP must be > 0, got {step}")));
            }
            if stop < start {
                return Err(err(format!("STOP ({stop}) is below START ({start})")));
            }
            // Counted, not accumulated, and rounded to 13 significant digits, so 0:1:0.1 gives
            // 0.3 and not 0.30000000000000004; a last value within rounding of STOP is STOP.
            let tolerance = 1e-9;
            let count = ((stop - start) / step + tolerance).floor() + 1.0;
            if count > MAX_GRID_POINTS as f64 {
                return Err(err(format!("{count} values, at most {MAX_GRID_POINTS}")));
            }
            (0..count as usize)
                .map(|i| {
                    let v = start + i as f64 * step;
                    if (v - stop).abs() <= tolerance * step {
                        stop
                    } else {
                        round_13(v)
                    }
                })
                .collect()
        } else {
            range
                .split(',')
                .map(|s| number("value", s))
                .collect::<Result<Vec<f64>, _>>()?
        };
        Axis::new(param, values).map_err(|e| match e {
            SweepError::Axis { reason, .. } => err(reason),
            other => other,
        })
    }
}

/// `v` to 13 significant digits (a decimal grid's value without the rounding of its counting).
fn round_13(v: f64) -> f64 {
    format!("{v:.12e}").parse().unwrap_or(v)
}

/// What to sweep.
#[derive(Debug, Clone, PartialEq)]
pub struct SweepConfig {
    /// Case, sensor, plant, mismatch and disturbance every point starts from.
    pub base: ClosedLoopConfig,
    /// One or two axes; the grid is their product, the first axis outermost.
    pub axes: Vec<Axis>,
    /// The sine disturbance's frequency where [`Param::DisturbanceNm`] is swept.
    pub disturbance_frequency_hz: f64,
}

impl SweepConfig {
    pub fn new(base: ClosedLoopConfig, axes: Vec<Axis>) -> Self {
        Self {
            base,
            axes,
            disturbance_frequency_hz: DEFAULT_DISTURBANCE_FREQUENCY_HZ,
        }
    }
}

/// A sweep that cannot run at all.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum SweepError {
    #[error("{spec}: {reason}")]
    Axis { spec: String, reason: String },
    #[error("axes: {0}")]
    Axes(String),
    #[error("gains: {0}")]
    NoGains(String),
    #[error("gains[{index}] ({kind}): {source}")]
    Gains {
        index: usize,
        kind: &'static str,
        source: GainError,
    },
    #[error("{0}")]
    Config(SimError),
}

impl SweepError {
    fn axis(spec: String, reason: impl Into<String>) -> Self {
        SweepError::Axis {
            spec,
            reason: reason.into(),
        }
    }
}

/// What became of one cell.
#[derive(Debug, Clone, PartialEq)]
pub enum Outcome {
    /// The run went to the end; its figures.
    Ran { figures: Figures },
    /// The plant's state became non-finite or its mass matrix singular at `t_s`.
    Diverged { t_s: f64, reason: String },
    /// The run could not be set up at this point.
    Failed { reason: String },
}

impl Outcome {
    pub fn figures(&self) -> Option<&Figures> {
        match self {
            Outcome::Ran { figures } => Some(figures),
            _ => None,
        }
    }

    /// `ran`, `diverged`, `failed`.
    pub fn status(&self) -> &'static str {
        match self {
            Outcome::Ran { .. } => "ran",
            Outcome::Diverged { .. } => "diverged",
            Outcome::Failed { .. } => "failed",
        }
    }
}

/// One grid point × one controller.
#[derive(Debug, Clone, PartialEq)]
pub struct Cell {
    /// Index of the point in the grid (first axis outermost).
    pub point: usize,
    /// The parameters' values at the point, one per axis.
    pub values: Vec<f64>,
    pub controller: ControllerKind,
    pub outcome: Outcome,
}

/// The metric grid: every point × every controller, point-major, controllers in the order of
/// the gains given.
#[derive(Debug, Clone, PartialEq)]
pub struct SweepResult {
    pub axes: Vec<Axis>,
    pub controllers: Vec<ControllerKind>,
    /// Section 4 stability warnings per controller (they depend on the gains only).
    pub warnings: Vec<Vec<String>>,
    pub cells: Vec<Cell>,
}

impl SweepResult {
    /// The cell at grid indices `at` (one per axis) for controller number `controller`.
    pub fn cell(&self, at: &[usize], controller: usize) -> Option<&Cell> {
        let mut point = 0;
        for (axis, &i) in self.axes.iter().zip(at) {
            if i >= axis.values.len() {
                return None;
            }
            point = point * axis.values.len() + i;
        }
        self.cells.get(point * self.controllers.len() + controller)
    }
}

/// How far a sweep has got.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Progress {
    pub done: usize,
    pub total: usize,
}

/// A checked sweep: everything [`Sweep::run_cell`] needs, borrowed.
#[derive(Debug, Clone, Copy)]
pub struct Sweep<'a> {
    model: &'a ArmModel,
    gains: &'a [ControllerGains],
    cfg: &'a SweepConfig,
    points: usize,
}

impl<'a> Sweep<'a> {
    /// Checks what would fail every cell alike: the axes, the gains against the arm, the sensor
    /// and plant of the base configuration.
    pub fn new(
        model: &'a ArmModel,
        gains: &'a [ControllerGains],
        cfg: &'a SweepConfig,
    ) -> Result<Self, SweepError> {
        if cfg.axes.is_empty() || cfg.axes.len() > 2 {
            return Err(SweepError::Axes(format!(
                "one or two, got {}",
                cfg.axes.len()
            )));
        }
        if cfg.axes.len() == 2 && cfg.axes[0].param == cfg.axes[1].param {
            return Err(SweepError::Axes(format!(
                "{} given twice",
                cfg.axes[0].param.name()
            )));
        }
        for a in &cfg.axes {
            if a.values.is_empty() {
                return Err(SweepError::axis(a.param.name().into(), "no values"));
            }
            for v in &a.values {
                a.param
                    .check(*v)
                    .map_err(|r| SweepError::axis(a.param.name().into(), r))?;
            }
            let needed = match (a.param, cfg.base.sensor) {
                (Param::HallResolutionDeg, SensorModel::Hall(_)) => None,
                (Param::HallResolutionDeg, _) => Some("the hall sensor"),
                (Param::DriveIncrements, SensorModel::Drive(_)) => None,
                (Param::DriveIncrements, _) => Some("a drive sensor (drive, drive-rpm)"),
                _ => None,
            };
            if let Some(needed) = needed {
                return Err(SweepError::axis(
                    a.param.name().into(),
                    format!(
                        "needs {needed}, the sweep's sensor is {}",
                        cfg.base.sensor.name()
                    ),
                ));
            }
        }
        let points: usize = cfg.axes.iter().map(|a| a.values.len()).product();
        if points > MAX_GRID_POINTS {
            return Err(SweepError::Axes(format!(
                "{points} grid points, at most {MAX_GRID_POINTS}"
            )));
        }
        let f = cfg.disturbance_frequency_hz;
        if !(f.is_finite() && f > 0.0) {
            return Err(SweepError::Config(SimError::Config {
                field: "disturbance_frequency_hz".into(),
                reason: format!("must be > 0, got {f}"),
            }));
        }
        if gains.is_empty() {
            return Err(SweepError::NoGains("no controller to run".into()));
        }
        for (index, g) in gains.iter().enumerate() {
            let kind = g.kind();
            if gains[..index].iter().any(|o| o.kind() == kind) {
                return Err(SweepError::NoGains(format!(
                    "{} given twice (one gain set per controller)",
                    kind.label()
                )));
            }
            g.validate(model.dof())
                .map_err(|source| SweepError::Gains {
                    index,
                    kind: kind.label(),
                    source,
                })?;
        }
        // The base sensor and plant on the base true arm: a drive sensor on an arm without
        // drivetrains, a bad base period and the like fail here, not in every cell.
        let base = &cfg.base;
        let true_model = model.scaled(&base.mismatch).map_err(|e| {
            SweepError::Config(SimError::Config {
                field: e.field,
                reason: e.reason,
            })
        })?;
        let q0 = &base.case.initial_q_rad;
        let plant = Plant::new(true_model, base.plant, q0, &vec![0.0; model.dof()])
            .map_err(SweepError::Config)?;
        Sensor::for_arm(base.sensor, plant.model(), base.plant.control_period_s, q0)
            .map_err(SweepError::Config)?;
        Ok(Self {
            model,
            gains,
            cfg,
            points,
        })
    }

    /// Grid points × controllers.
    pub fn cells(&self) -> usize {
        self.points * self.gains.len()
    }

    /// The parameters' values at grid point `point`, one per axis (first axis outermost).
    pub fn values(&self, point: usize) -> Vec<f64> {
        let mut rest = point;
        let mut out = vec![0.0; self.cfg.axes.len()];
        for (k, axis) in self.cfg.axes.iter().enumerate().rev() {
            let n = axis.values.len();
            out[k] = axis.values[rest % n];
            rest /= n;
        }
        out
    }

    /// The closed-loop configuration at grid point `point`: the base with the values written in.
    pub fn point_config(&self, point: usize) -> ClosedLoopConfig {
        let mut c = self.cfg.base.clone();
        for (axis, v) in self.cfg.axes.iter().zip(self.values(point)) {
            apply(&mut c, axis.param, v, self.cfg);
        }
        c
    }

    /// The arm at grid point `point` where a parameter changes it (`None`: the sweep's own).
    pub fn point_model(&self, point: usize) -> Result<Option<ArmModel>, String> {
        let values = self.values(point);
        let Some(increments) = self
            .cfg
            .axes
            .iter()
            .zip(&values)
            .find(|(a, _)| a.param == Param::DriveIncrements)
            .map(|(_, v)| *v)
        else {
            return Ok(None);
        };
        let mut joints = self.model.joints().to_vec();
        for (k, j) in joints.iter_mut().enumerate() {
            let d = j
                .drivetrain
                .as_mut()
                .ok_or_else(|| format!("drive-increments: joint[{k}] has no drivetrain"))?;
            d.increments_per_motor_turn = increments;
        }
        ArmModel::new(
            self.model.name(),
            joints,
            self.model.gravity_m_s2(),
            *self.model.tool(),
        )
        .map(Some)
        .map_err(|e| e.to_string())
    }

    /// Runs cell `index` (point `index / controllers`, controller `index % controllers`).
    /// Deterministic: the same index gives the same cell, on any thread, in any order.
    pub fn run_cell(&self, index: usize) -> Cell {
        let (point, c) = (index / self.gains.len(), index % self.gains.len());
        let gains = &self.gains[c];
        let loop_cfg = self.point_config(point);
        let ctl_cfg = ControllerConfig::new(gains.clone(), loop_cfg.plant.control_period_s);
        let model = match self.point_model(point) {
            Ok(m) => m,
            Err(reason) => {
                return Cell {
                    point,
                    values: self.values(point),
                    controller: gains.kind(),
                    outcome: Outcome::Failed { reason },
                }
            }
        };
        let model = model.as_ref().unwrap_or(self.model);
        let outcome = match Controller::new(model, ctl_cfg) {
            Err(e) => Outcome::Failed {
                reason: e.to_string(),
            },
            Ok((mut ctl, _)) => match closed_loop::run(model, &mut ctl, &loop_cfg) {
                Ok(rec) => Outcome::Ran {
                    figures: figures::compute(&rec, &FiguresConfig::paper(model.dof())),
                },
                Err(e @ (SimError::NonFinite { t_s } | SimError::Singular { t_s, .. })) => {
                    Outcome::Diverged {
                        t_s,
                        reason: e.to_string(),
                    }
                }
                Err(e @ SimError::Config { .. }) => Outcome::Failed {
                    reason: e.to_string(),
                },
            },
        };
        Cell {
            point,
            values: self.values(point),
            controller: gains.kind(),
            outcome,
        }
    }

    /// The result of the cells `0..cells()`, given in index order.
    pub fn finish(&self, cells: Vec<Cell>) -> SweepResult {
        let delta_epsilon = 0.0;
        SweepResult {
            axes: self.cfg.axes.clone(),
            controllers: self.gains.iter().map(ControllerGains::kind).collect(),
            warnings: self
                .gains
                .iter()
                .map(|g| {
                    g.stability_warnings(delta_epsilon)
                        .iter()
                        .map(ToString::to_string)
                        .collect()
                })
                .collect(),
            cells,
        }
    }
}

/// Writes one parameter's value into a closed-loop configuration.
fn apply(c: &mut ClosedLoopConfig, param: Param, v: f64, cfg: &SweepConfig) {
    match param {
        Param::DelayPeriods => c.plant.control_delay_periods = v,
        Param::MismatchPct => {
            let factor = 1.0 + v / 100.0;
            c.mismatch.mass = cfg.base.mismatch.mass * factor;
            c.mismatch.inertia = cfg.base.mismatch.inertia * factor;
        }
        Param::HallResolutionDeg => {
            if let SensorModel::Hall(h) = &mut c.sensor {
                h.resolution_rad = v.to_radians();
            }
        }
        // In the model, not the loop's configuration: [`Sweep::point_model`].
        Param::DriveIncrements => {}
        Param::PeriodMs => {
            let base: &PlantConfig = &cfg.base.plant;
            let period_s = v / 1000.0;
            let substep_s = base.control_period_s / f64::from(base.substeps);
            // At most the base sub-step (RK4's stability margin, sim/plant.rs); 1e-9 keeps the
            // base period at exactly the base count.
            let substeps = (period_s / substep_s - 1e-9).ceil().max(1.0);
            c.plant.control_period_s = period_s;
            c.plant.substeps = substeps as u32;
        }
        Param::DisturbanceNm => {
            c.disturbance = Disturbance::Sine {
                amplitude_nm: [v; MAX_JOINTS],
                frequency_hz: cfg.disturbance_frequency_hz,
            }
        }
    }
}

/// Runs every cell in order on this thread, calling `progress` after each.
pub fn run(
    model: &ArmModel,
    gains: &[ControllerGains],
    cfg: &SweepConfig,
    progress: &mut dyn FnMut(Progress),
) -> Result<SweepResult, SweepError> {
    let sweep = Sweep::new(model, gains, cfg)?;
    let total = sweep.cells();
    let cells = (0..total)
        .map(|i| {
            let cell = sweep.run_cell(i);
            progress(Progress { done: i + 1, total });
            cell
        })
        .collect();
    Ok(sweep.finish(cells))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ranges_are_counted_not_accumulated() {
        let a = Axis::parse("delay-periods=0:3:0.5").unwrap();
        assert_eq!(a.param, Param::DelayPeriods);
        assert_eq!(a.values, [0.0, 0.5, 1.0, 1.5, 2.0, 2.5, 3.0]);
        let a = Axis::parse("mismatch-pct=-30:30:10").unwrap();
        assert_eq!(a.values, [-30.0, -20.0, -10.0, 0.0, 10.0, 20.0, 30.0]);
        // 0.1 · 3 = 0.30000000000000004: the last value is STOP itself.
        let a = Axis::parse("hall-resolution-deg=0:0.3:0.1").unwrap();
        assert_eq!(a.values.len(), 4);
        assert_eq!(a.values, [0.0, 0.1, 0.2, 0.3]);
        let a = Axis::parse("delay-periods=0:1:0.1").unwrap();
        assert_eq!(a.values[3], 0.3);
        assert_eq!(a.values[6], 0.6);
        assert_eq!(a.values[7], 0.7);
        let a = Axis::parse("period-ms=0.5,1,2").unwrap();
        assert_eq!(a.values, [0.5, 1.0, 2.0]);
        let a = Axis::parse("disturbance-nm=2:2:1").unwrap();
        assert_eq!(a.values, [2.0]);
    }

    #[test]
    fn bad_ranges_are_refused_with_the_reason() {
        let e = |s: &str| Axis::parse(s).unwrap_err().to_string();
        assert_eq!(
            e("delay-periods=0:3:0"),
            "delay-periods=0:3:0: STEP must be > 0, got 0"
        );
        assert_eq!(
            e("delay-periods=3:0:1"),
            "delay-periods=3:0:1: STOP (0) is below START (3)"
        );
        assert_eq!(
            e("delay-periods=0:20:1"),
            "delay-periods=0:20:1: delay-periods must be in [0, 16], got 17"
        );
        assert_eq!(
            e("mismatch-pct=-100:0:50"),
            "mismatch-pct=-100:0:50: mismatch-pct must be > -100, got -100"
        );
        assert_eq!(
            e("delay-periods=0:x:1"),
            "delay-periods=0:x:1: STOP: not a finite number: 'x'"
        );
        assert_eq!(
            e("delay-periods=0:1"),
            "delay-periods=0:1: expected START:STOP:STEP, got 2 parts"
        );
        assert!(e("latency=0:1:1").contains("unknown parameter 'latency' (one of delay-periods"));
        assert!(e("delay-periods").contains("expected NAME=START:STOP:STEP"));
        assert_eq!(
            e("period-ms=0:1:0.5"),
            "period-ms=0:1:0.5: period-ms must be in (0, 20], got 0"
        );
        assert_eq!(
            e("delay-periods=0:1e9:1"),
            "delay-periods=0:1e9:1: 1000000001 values, at most 2500"
        );
        assert_eq!(
            e("drive-increments=0,48"),
            "drive-increments=0,48: drive-increments must be ≥ 1, got 0"
        );
        assert_eq!(
            e("disturbance-nm=1,nan"),
            "disturbance-nm=1,nan: value: not a finite number: 'nan'"
        );
    }
}

//! The paper's comparison: the three controllers on `paper-arm` in the simulator, their metrics,
//! the paper's published figures beside them, and which of the paper's claims held.
//!
//! The claims (paper-notes item 15) are relative: DFONTSM-STA converges fastest on every joint (it must
//! settle on each joint, and no other controller sooner); it has the lowest terminal RMSE
//! (distance); both super-twisting variants chatter less than FONTSM on every joint (whole run,
//! as in the paper's tables; the detail also compares after the first second). Whatever the results, they are reported as computed: nothing is tuned
//! to make a claim hold.

use serde::Serialize;
use thiserror::Error;

use crate::closed_loop::{self, ClosedLoopConfig, Recording};
use crate::control::{
    Controller, ControllerConfig, ControllerError, ControllerGains, ControllerKind,
};
use crate::figures::{self, Figures, FiguresConfig};
use crate::model::ArmModel;
use crate::sim::{SensorModel, SimError};
use crate::trajectory::Case;

/// What to reproduce.
#[derive(Debug, Clone, PartialEq)]
pub struct ReproduceConfig {
    pub case: Case,
    /// `paper-sim` or `paper-experiment`.
    pub gains: String,
    pub sensor: SensorModel,
}

/// A reproduction failed to run.
#[derive(Debug, Error)]
pub enum ReproduceError {
    #[error("--gains: unknown preset '{0}' (paper-sim, paper-experiment)")]
    UnknownGains(String),
    #[error("{kind}: {source}")]
    Controller {
        kind: &'static str,
        source: ControllerError,
    },
    #[error("{kind}: simulation failed: {source}")]
    Sim {
        kind: &'static str,
        source: SimError,
    },
}

/// One controller's run.
#[derive(Debug, Clone)]
pub struct Run {
    pub kind: ControllerKind,
    pub warnings: Vec<String>,
    pub metrics: Figures,
    pub recording: Recording,
}

/// The paper's published figures for one controller (Tables 7–9 or 12–14).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct PaperFigures {
    pub convergence_s: [f64; 4],
    pub chattering_nm: [f64; 4],
    /// x, y, z, distance (mm).
    pub terminal_rmse_mm: [f64; 4],
}

/// The paper's figures for `gains` (`paper-sim` → Tables 7–9, `paper-experiment` → 12–14).
pub fn paper_figures(kind: ControllerKind, gains: &str) -> Option<PaperFigures> {
    let sim = match gains {
        "paper-sim" => true,
        "paper-experiment" => false,
        _ => return None,
    };
    let f = |c: [f64; 4], ch: [f64; 4], t: [f64; 4]| PaperFigures {
        convergence_s: c,
        chattering_nm: ch,
        terminal_rmse_mm: t,
    };
    Some(match (kind, sim) {
        (ControllerKind::DfontsmSta, true) => f(
            [0.101, 0.090, 0.036, 0.021],
            [4.2875, 3.5760, 0.7294, 2.0093],
            [0.1126, 2.3329, 1.5838, 2.8220],
        ),
        (ControllerKind::FontsmSta, true) => f(
            [0.409, 0.464, 0.515, 0.067],
            [3.7355, 4.3541, 0.6397, 2.1479],
            [0.5165, 4.1434, 3.2514, 5.2921],
        ),
        (ControllerKind::Fontsm, true) => f(
            [0.443, 0.464, 1.309, 0.098],
            [12.7760, 7.4774, 0.9683, 4.2029],
            [1.2403, 5.4771, 3.6918, 6.7206],
        ),
        (ControllerKind::DfontsmSta, false) => f(
            [0.0, 0.0, 6.188, 5.562],
            [0.0095, 0.0112, 0.0204, 0.0151],
            [0.983, 2.584, 1.984, 3.403],
        ),
        (ControllerKind::FontsmSta, false) => f(
            [0.474, 0.075, 6.395, 5.934],
            [0.0108, 0.0207, 0.0181, 0.022],
            [1.524, 4.730, 2.509, 5.567],
        ),
        (ControllerKind::Fontsm, false) => f(
            [0.548, 0.229, 7.101, 7.057],
            [0.0207, 0.0229, 0.0379, 0.0336],
            [3.212, 4.090, 5.111, 7.292],
        ),
    })
}

/// Whether one claim held, with a sentence saying why.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Claim {
    pub claim: &'static str,
    pub held: bool,
    pub detail: String,
}

/// Runs the three controllers (DFONTSM-STA, FONTSM-STA, FONTSM) on the case, with the preset
/// `cfg.gains`.
pub fn run_all(model: &ArmModel, cfg: &ReproduceConfig) -> Result<Vec<Run>, ReproduceError> {
    let gains = ControllerKind::ALL
        .into_iter()
        .map(|kind| {
            ControllerGains::preset(kind, &cfg.gains)
                .ok_or_else(|| ReproduceError::UnknownGains(cfg.gains.clone()))
        })
        .collect::<Result<Vec<_>, _>>()?;
    run_gains(
        model,
        &ClosedLoopConfig::new(cfg.case.clone(), cfg.sensor),
        gains,
    )
}

/// Runs each controller of `gains` (any gains: a preset, tuned ones) under `loop_cfg`.
pub fn run_gains(
    model: &ArmModel,
    loop_cfg: &ClosedLoopConfig,
    gains: Vec<ControllerGains>,
) -> Result<Vec<Run>, ReproduceError> {
    let metrics_cfg = FiguresConfig::paper(model.dof());
    gains
        .into_iter()
        .map(|gains| {
            let kind = gains.kind();
            let ctl_cfg = ControllerConfig::new(gains, loop_cfg.plant.control_period_s);
            let (mut ctl, warnings) =
                Controller::new(model, ctl_cfg).map_err(|source| ReproduceError::Controller {
                    kind: kind.label(),
                    source,
                })?;
            let recording = closed_loop::run(model, &mut ctl, loop_cfg).map_err(|source| {
                ReproduceError::Sim {
                    kind: kind.label(),
                    source,
                }
            })?;
            Ok(Run {
                kind,
                warnings: warnings.iter().map(ToString::to_string).collect(),
                metrics: figures::compute(&recording, &metrics_cfg),
                recording,
            })
        })
        .collect()
}

fn find(runs: &[Run], kind: ControllerKind) -> Option<&Run> {
    runs.iter().find(|r| r.kind == kind)
}

/// Evaluates the paper's three relative claims on our runs.
pub fn claims(runs: &[Run]) -> Vec<Claim> {
    let (Some(d), Some(s), Some(f)) = (
        find(runs, ControllerKind::DfontsmSta),
        find(runs, ControllerKind::FontsmSta),
        find(runs, ControllerKind::Fontsm),
    ) else {
        return Vec::new();
    };
    let conv = |r: &Run, i: usize| r.metrics.convergence_s[i].unwrap_or(f64::INFINITY);
    let n = d.metrics.convergence_s.len();
    let never: Vec<String> = (0..n)
        .filter(|&i| d.metrics.convergence_s[i].is_none())
        .map(|i| format!("joint {}", i + 1))
        .collect();
    let slower: Vec<String> = (0..n)
        .filter(|&i| {
            d.metrics.convergence_s[i].is_some() && conv(d, i) > conv(s, i).min(conv(f, i))
        })
        .map(|i| format!("joint {}", i + 1))
        .collect();
    let mut why = Vec::new();
    if !never.is_empty() {
        why.push(format!(
            "DFONTSM-STA never settled within the threshold on {}",
            never.join(", ")
        ));
    }
    if !slower.is_empty() {
        why.push(format!(
            "another controller settled sooner on {}",
            slower.join(", ")
        ));
    }
    let fastest = Claim {
        claim: "DFONTSM-STA converges fastest on every joint",
        held: why.is_empty(),
        detail: if why.is_empty() {
            "it settled first on every joint".into()
        } else {
            why.join("; ")
        },
    };
    let dist = |r: &Run| r.metrics.terminal_rmse_mm.distance;
    let lowest = Claim {
        claim: "DFONTSM-STA has the lowest terminal RMSE",
        held: dist(d) < dist(s) && dist(d) < dist(f),
        detail: format!(
            "distance RMSE {:.3} mm (DFONTSM-STA) vs {:.3} (FONTSM-STA) and {:.3} (FONTSM)",
            dist(d),
            dist(s),
            dist(f)
        ),
    };
    let chat = |r: &Run, i: usize| r.metrics.chattering_nm[i];
    let louder: Vec<String> = (0..n)
        .flat_map(|i| {
            [(d, "DFONTSM-STA"), (s, "FONTSM-STA")]
                .into_iter()
                .filter(move |(r, _)| chat(r, i) >= chat(f, i))
                .map(move |(_, name)| format!("{name} on joint {}", i + 1))
        })
        .collect();
    let late: Vec<String> = (0..n)
        .flat_map(|i| {
            [(d, "DFONTSM-STA"), (s, "FONTSM-STA")]
                .into_iter()
                .filter(move |(r, _)| {
                    r.metrics.chattering_after_1s_nm[i] >= f.metrics.chattering_after_1s_nm[i]
                })
                .map(move |(_, name)| format!("{name} on joint {}", i + 1))
        })
        .collect();
    let after = if late.is_empty() {
        "; also after the first second".to_string()
    } else {
        format!(
            "; after the first second FONTSM chatters less than {}",
            late.join(", ")
        )
    };
    let smoother = Claim {
        claim: "both STA variants chatter less than FONTSM",
        held: louder.is_empty(),
        detail: if louder.is_empty() {
            format!("on every joint over the whole run{after}")
        } else {
            format!("not for {} (whole run){after}", louder.join(", "))
        },
    };
    vec![fastest, lowest, smoother]
}

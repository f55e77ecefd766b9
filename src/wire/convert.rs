//! From `torqued.v1` messages to the core's types, with the field path in every error, and back.

use crate::control::{
    ControlOutput, ControllerConfig, ControllerGains, ControllerKind, DfontsmStaGains, FontsmGains,
    FontsmStaGains,
};
use crate::model::ArmModel;
use crate::session::{Command, SessionConfig, Start, UpdateMode, VelocitySource};
use crate::trajectory::{SineJoint, Sinusoid, Trajectory, Waypoint, Waypoints};
use crate::wire::proto::v1 as pb;

/// A field of a message and what is wrong with it; the server answers it as INVALID_ARGUMENT
/// with the message `field: reason`.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{field}: {reason}")]
pub struct FieldError {
    /// A path such as `controller.gains.k1`.
    pub field: String,
    pub reason: String,
}

/// The trailer that names the offending field, so a client need not parse the message.
pub const FIELD_TRAILER: &str = "torqued-field";

impl From<FieldError> for tonic::Status {
    fn from(e: FieldError) -> Self {
        let mut s = tonic::Status::invalid_argument(e.to_string());
        // A field path is ASCII (names, dots, brackets); one that is not is just not sent.
        if let Ok(v) = e.field.parse() {
            s.metadata_mut().insert(FIELD_TRAILER, v);
        }
        s
    }
}

/// The error for `field`.
pub fn invalid(field: &str, reason: impl std::fmt::Display) -> FieldError {
    FieldError {
        field: field.to_string(),
        reason: reason.to_string(),
    }
}

pub(crate) fn model(spec: Option<&pb::ArmModelSpec>) -> Result<ArmModel, FieldError> {
    match spec.and_then(|s| s.source.as_ref()) {
        None => Err(invalid("model", "required: a preset name or a TOML model")),
        Some(pb::arm_model_spec::Source::Preset(name)) => ArmModel::preset(name).ok_or_else(|| {
            invalid(
                "model.preset",
                format!(
                    "unknown model '{name}' (built in: {})",
                    ArmModel::PRESETS.join(", ")
                ),
            )
        }),
        Some(pb::arm_model_spec::Source::Toml(text)) => {
            crate::model_file::parse(text, "model.toml").map_err(|e| invalid("model.toml", e))
        }
    }
}

fn kind(k: i32) -> Result<ControllerKind, FieldError> {
    match pb::ControllerKind::try_from(k) {
        Ok(pb::ControllerKind::Fontsm) => Ok(ControllerKind::Fontsm),
        Ok(pb::ControllerKind::FontsmSta) => Ok(ControllerKind::FontsmSta),
        Ok(pb::ControllerKind::DfontsmSta) => Ok(ControllerKind::DfontsmSta),
        _ => Err(invalid(
            "controller.kind",
            format!("must be FONTSM, FONTSM_STA or DFONTSM_STA, got {k}"),
        )),
    }
}

/// The proto enum for a controller kind.
pub fn kind_to_proto(k: ControllerKind) -> pb::ControllerKind {
    match k {
        ControllerKind::Fontsm => pb::ControllerKind::Fontsm,
        ControllerKind::FontsmSta => pb::ControllerKind::FontsmSta,
        ControllerKind::DfontsmSta => pb::ControllerKind::DfontsmSta,
    }
}

/// The inverse of [`gains`]: per-joint gains as the proto's controller (a tuning job's result).
pub fn gains_to_proto(g: &ControllerGains) -> pb::ControllerSpec {
    use pb::controller_spec::Gains;
    let gains = match g {
        ControllerGains::Fontsm(js) => Gains::Fontsm(pb::FontsmGainSet {
            joints: js
                .iter()
                .map(|g| pb::FontsmGains {
                    k: g.k,
                    alpha: g.alpha,
                    lambda: g.lambda,
                    k1: g.k1,
                    k2: g.k2,
                    b: g.b,
                })
                .collect(),
        }),
        ControllerGains::FontsmSta(js) => Gains::FontsmSta(pb::FontsmStaGainSet {
            joints: js
                .iter()
                .map(|g| pb::FontsmStaGains {
                    k: g.k,
                    alpha: g.alpha,
                    lambda: g.lambda,
                    rho1: g.rho1,
                    rho3: g.rho3,
                })
                .collect(),
        }),
        ControllerGains::DfontsmSta(js) => Gains::DfontsmSta(pb::DfontsmStaGainSet {
            joints: js
                .iter()
                .map(|g| pb::DfontsmStaGains {
                    k0: g.k0,
                    delta0: g.delta0,
                    rho0: g.rho0,
                    alpha_kappa: g.alpha_kappa,
                    alpha: g.alpha,
                    lambda: g.lambda,
                    rho1: g.rho1,
                    rho3: g.rho3,
                })
                .collect(),
        }),
    };
    pb::ControllerSpec {
        kind: kind_to_proto(g.kind()) as i32,
        gains: Some(gains),
    }
}

pub fn gains(spec: &pb::ControllerSpec) -> Result<ControllerGains, FieldError> {
    use pb::controller_spec::Gains;
    let k = kind(spec.kind)?;
    let mismatch = |given: &str| {
        invalid(
            "controller.gains",
            format!("{given} gains given for a {} controller", k.label()),
        )
    };
    match &spec.gains {
        None => Err(invalid(
            "controller.gains",
            "required: a preset or one gain set per joint",
        )),
        Some(Gains::Preset(name)) => ControllerGains::preset(k, name).ok_or_else(|| {
            invalid(
                "controller.preset",
                format!("unknown preset '{name}' (paper-sim, paper-experiment)"),
            )
        }),
        Some(Gains::Fontsm(set)) if k == ControllerKind::Fontsm => Ok(ControllerGains::Fontsm(
            set.joints
                .iter()
                .map(|g| FontsmGains {
                    k: g.k,
                    alpha: g.alpha,
                    lambda: g.lambda,
                    k1: g.k1,
                    k2: g.k2,
                    b: g.b,
                })
                .collect(),
        )),
        Some(Gains::FontsmSta(set)) if k == ControllerKind::FontsmSta => {
            Ok(ControllerGains::FontsmSta(
                set.joints
                    .iter()
                    .map(|g| FontsmStaGains {
                        k: g.k,
                        alpha: g.alpha,
                        lambda: g.lambda,
                        rho1: g.rho1,
                        rho3: g.rho3,
                    })
                    .collect(),
            ))
        }
        Some(Gains::DfontsmSta(set)) if k == ControllerKind::DfontsmSta => {
            Ok(ControllerGains::DfontsmSta(
                set.joints
                    .iter()
                    .map(|g| DfontsmStaGains {
                        k0: g.k0,
                        delta0: g.delta0,
                        rho0: g.rho0,
                        alpha_kappa: g.alpha_kappa,
                        alpha: g.alpha,
                        lambda: g.lambda,
                        rho1: g.rho1,
                        rho3: g.rho3,
                    })
                    .collect(),
            ))
        }
        Some(Gains::Fontsm(_)) => Err(mismatch("FONTSM")),
        Some(Gains::FontsmSta(_)) => Err(mismatch("FONTSM-STA")),
        Some(Gains::DfontsmSta(_)) => Err(mismatch("DFONTSM-STA")),
    }
}

/// A trajectory message; `field` prefixes every error path.
pub fn trajectory(t: Option<&pb::Trajectory>, field: &str) -> Result<Trajectory, FieldError> {
    use pb::trajectory::Kind;
    let err =
        |e: crate::trajectory::TrajectoryError| invalid(&format!("{field}.{}", e.field), e.reason);
    match t.and_then(|t| t.kind.as_ref()) {
        None => Err(invalid(
            field,
            "required: sinusoid, waypoints or minimum_jerk",
        )),
        Some(Kind::Sinusoid(s)) => Sinusoid::new(
            s.joints
                .iter()
                .map(|j| SineJoint {
                    amplitude_rad: j.amplitude_rad,
                    frequency_hz: j.frequency_hz,
                    phase_rad: j.phase_rad,
                    offset_rad: j.offset_rad,
                })
                .collect(),
        )
        .map(Trajectory::Sinusoid)
        .map_err(err),
        Some(Kind::Waypoints(w)) => {
            let points: Vec<Waypoint> = w
                .points
                .iter()
                .map(|p| Waypoint {
                    t_s: p.t_s,
                    q_rad: p.q_rad.clone(),
                    qd_rad_s: (!p.qd_rad_s.is_empty()).then(|| p.qd_rad_s.clone()),
                    qdd_rad_s2: (!p.qdd_rad_s2.is_empty()).then(|| p.qdd_rad_s2.clone()),
                })
                .collect();
            Waypoints::new(&points)
                .map(Trajectory::Waypoints)
                .map_err(err)
        }
        Some(Kind::MinimumJerk(m)) => {
            Trajectory::min_jerk(&m.from_rad, &m.to_rad, m.start_s, m.duration_s).map_err(err)
        }
    }
}

/// A trajectory update's mode.
/// A sinusoid back to its message (the cases' trajectories); `None` for waypoints, which keep
/// only their fitted quintics.
pub fn trajectory_to_proto(t: &Trajectory) -> Option<pb::Trajectory> {
    match t {
        Trajectory::Sinusoid(s) => Some(pb::Trajectory {
            kind: Some(pb::trajectory::Kind::Sinusoid(pb::Sinusoid {
                joints: s
                    .joints()
                    .iter()
                    .map(|j| pb::SineJoint {
                        amplitude_rad: j.amplitude_rad,
                        frequency_hz: j.frequency_hz,
                        phase_rad: j.phase_rad,
                        offset_rad: j.offset_rad,
                    })
                    .collect(),
            })),
        }),
        Trajectory::Waypoints(_) => None,
    }
}

pub fn update_mode(u: &pb::TrajectoryUpdate) -> Result<UpdateMode, FieldError> {
    match pb::UpdateMode::try_from(u.mode) {
        Ok(pb::UpdateMode::Replace) | Ok(pb::UpdateMode::Unspecified) => Ok(UpdateMode::Replace),
        Ok(pb::UpdateMode::Splice) => Ok(UpdateMode::Splice {
            at_s: u.splice_at_s,
            blend_s: u.blend_s,
        }),
        Err(_) => Err(invalid(
            "trajectory.mode",
            format!("unknown mode {}", u.mode),
        )),
    }
}

/// A CreateSession request as a session configuration.
pub fn session_config(req: &pb::CreateSessionRequest) -> Result<SessionConfig, FieldError> {
    let arm = model(req.model.as_ref())?;
    let spec = req
        .controller
        .as_ref()
        .ok_or_else(|| invalid("controller", "required"))?;
    let g = gains(spec)?;
    g.validate(arm.dof())
        .map_err(|e| invalid(&format!("controller.{}", e.field), e.reason))?;
    let period = if req.control_period_s == 0.0 {
        1e-3
    } else {
        req.control_period_s
    };
    if !(period.is_finite() && period > 0.0 && period <= 1.0) {
        return Err(invalid(
            "control_period_s",
            format!("must be in (0, 1] s, got {period}"),
        ));
    }
    let mut ctl = ControllerConfig::new(g, period);
    if !req.torque_limits_nm.is_empty() {
        if req.torque_limits_nm.len() != arm.dof() {
            return Err(invalid(
                "torque_limits_nm",
                format!(
                    "expected {} values (one per joint), got {}",
                    arm.dof(),
                    req.torque_limits_nm.len()
                ),
            ));
        }
        if let Some(j) = req
            .torque_limits_nm
            .iter()
            .position(|v| !(v.is_finite() && *v > 0.0))
        {
            return Err(invalid(
                &format!("torque_limits_nm[{j}]"),
                "must be a finite number > 0",
            ));
        }
        ctl.torque_limits_nm = Some(req.torque_limits_nm.clone());
    }
    let velocity = match pb::VelocitySource::try_from(req.velocity_source) {
        Ok(pb::VelocitySource::Unspecified) | Ok(pb::VelocitySource::Client) => {
            VelocitySource::Client
        }
        Ok(pb::VelocitySource::Estimated) => VelocitySource::Estimate,
        Err(_) => {
            return Err(invalid(
                "velocity_source",
                format!("unknown value {}", req.velocity_source),
            ))
        }
    };
    let mut cfg = SessionConfig::new(arm, ctl, velocity);
    if req.deadline_offset_s != 0.0 {
        cfg.deadline_offset_s = Some(req.deadline_offset_s);
    }
    if req.initial_trajectory.is_some() {
        cfg.trajectory = Some(trajectory(
            req.initial_trajectory.as_ref(),
            "initial_trajectory",
        )?);
    }
    cfg.start = start(req.start)?;
    if req.start_blend_s != 0.0 {
        if !(req.start_blend_s.is_finite() && req.start_blend_s > 0.0) {
            return Err(invalid(
                "start_blend_s",
                format!(
                    "must be a finite number of seconds > 0 (0: the default {}), got {}",
                    crate::session::DEFAULT_START_BLEND_S,
                    req.start_blend_s
                ),
            ));
        }
        cfg.start_blend_s = req.start_blend_s;
    }
    Ok(cfg)
}

/// A session's start; `None` (UNSPECIFIED) leaves the session's documented default.
pub fn start(value: i32) -> Result<Option<Start>, FieldError> {
    match pb::SessionStart::try_from(value) {
        Ok(pb::SessionStart::Unspecified) => Ok(None),
        Ok(pb::SessionStart::FromState) => Ok(Some(Start::FromState)),
        Ok(pb::SessionStart::AsGiven) => Ok(Some(Start::AsGiven)),
        Err(_) => Err(invalid(
            "start",
            format!(
                "must be SESSION_START_FROM_STATE, SESSION_START_AS_GIVEN or unspecified, got {value}"
            ),
        )),
    }
}

/// The proto enum for a session's start.
pub fn start_to_proto(s: Start) -> pb::SessionStart {
    match s {
        Start::FromState => pb::SessionStart::FromState,
        Start::AsGiven => pb::SessionStart::AsGiven,
    }
}

/// A command as its message (allocates the repeated fields).
pub fn torque(cmd: &Command, n: usize) -> pb::TorqueCommand {
    let c: &ControlOutput = &cmd.control;
    pb::TorqueCommand {
        seq: cmd.seq,
        t_s: cmd.t_s,
        tau_nm: c.tau_nm[..n].to_vec(),
        deadline_s: cmd.deadline_s,
        diagnostics: Some(pb::Diagnostics {
            e_rad: c.e_rad[..n].to_vec(),
            s: c.s[..n].to_vec(),
            k_star: c.k_star[..n].to_vec(),
            clipped: c.clipped[..n].to_vec(),
        }),
        missed_periods: cmd.missed_periods,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_field_error_names_its_field_in_a_trailer_too() {
        let s = tonic::Status::from(invalid("spec.controllers[1].preset", "unknown"));
        assert_eq!(s.code(), tonic::Code::InvalidArgument);
        assert_eq!(s.message(), "spec.controllers[1].preset: unknown");
        let field = s
            .metadata()
            .get(FIELD_TRAILER)
            .and_then(|v| v.to_str().ok());
        assert_eq!(field, Some("spec.controllers[1].preset"));
    }

    #[test]
    fn explicit_gains_round_trip_through_their_message() {
        for kind in ControllerKind::ALL {
            for preset in ControllerGains::PRESETS {
                let g = ControllerGains::preset(kind, preset).expect("preset");
                assert_eq!(
                    gains(&gains_to_proto(&g)).expect("valid"),
                    g,
                    "{kind:?} {preset}"
                );
            }
        }
    }
}

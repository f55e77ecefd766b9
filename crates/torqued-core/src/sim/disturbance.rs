//! External torque disturbances for robustness studies, as functions of time.

use crate::linalg::JointArray;

/// An external joint torque added to the plant's input (not seen by the controller).
#[derive(Debug, Clone, PartialEq, Default)]
pub enum Disturbance {
    #[default]
    None,
    /// A constant torque on each joint from `start_s` on.
    Step { start_s: f64, torque_nm: JointArray },
    /// amplitude_i · sin(2π f t) on each joint.
    Sine {
        amplitude_nm: JointArray,
        frequency_hz: f64,
    },
}

impl Disturbance {
    /// Writes the disturbance torque at `t_s` into `out` (one entry per joint).
    pub fn torque_nm(&self, t_s: f64, out: &mut [f64]) {
        match self {
            Disturbance::None => out.fill(0.0),
            Disturbance::Step { start_s, torque_nm } => {
                for (o, v) in out.iter_mut().zip(torque_nm) {
                    *o = if t_s >= *start_s { *v } else { 0.0 };
                }
            }
            Disturbance::Sine {
                amplitude_nm,
                frequency_hz,
            } => {
                let s = (std::f64::consts::TAU * frequency_hz * t_s).sin();
                for (o, a) in out.iter_mut().zip(amplitude_nm) {
                    *o = a * s;
                }
            }
        }
    }
}

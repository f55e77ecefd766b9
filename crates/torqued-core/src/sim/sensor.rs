//! What the controller sees of the plant.
//!
//! * `ideal`: the true q and q̇.
//! * `hall`: the paper's arm (paper-notes item 14): q quantised to the joint resolution (0.3°, rounded to
//!   the nearest step), and q̇ estimated from the quantised q by a second-order Levant
//!   differentiator ([`crate::differentiator`]). Estimator error figures: README, from
//!   `cargo run --release --example hall_estimator`.

use crate::differentiator::LevantDifferentiator;
use crate::linalg::JointArray;
use crate::model::MAX_JOINTS;

/// Settings of the hall sensor model.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HallConfig {
    /// Joint-side resolution of the position sensor.
    pub resolution_rad: f64,
    /// The differentiator's bound L on |q'''|.
    pub lipschitz_rad_s3: f64,
    /// Differentiator Euler sub-steps per sample.
    pub substeps: u32,
}

impl Default for HallConfig {
    fn default() -> Self {
        Self {
            resolution_rad: 0.3f64.to_radians(),
            lipschitz_rad_s3: 10.0,
            substeps: 10,
        }
    }
}

/// Which sensor model to simulate.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub enum SensorModel {
    #[default]
    Ideal,
    Hall(HallConfig),
}

impl SensorModel {
    pub fn name(&self) -> &'static str {
        match self {
            SensorModel::Ideal => "ideal",
            SensorModel::Hall(_) => "hall",
        }
    }
    /// `ideal` or `hall` (with default settings).
    pub fn by_name(name: &str) -> Option<Self> {
        match name {
            "ideal" => Some(SensorModel::Ideal),
            "hall" => Some(SensorModel::Hall(HallConfig::default())),
            _ => None,
        }
    }
}

/// A sensor with its estimator state, one channel per joint.
#[derive(Debug, Clone)]
pub struct Sensor {
    model: SensorModel,
    n: usize,
    diff: [LevantDifferentiator; MAX_JOINTS],
}

impl Sensor {
    /// A sensor for `n` joints sampled every `period_s`, the arm at rest at `q0`.
    pub fn new(model: SensorModel, n: usize, period_s: f64, q0: &[f64]) -> Self {
        let cfg = match model {
            SensorModel::Hall(c) => c,
            SensorModel::Ideal => HallConfig::default(),
        };
        let mut diff =
            [LevantDifferentiator::new(cfg.lipschitz_rad_s3, period_s, cfg.substeps, 0.0);
                MAX_JOINTS];
        for (d, q) in diff.iter_mut().zip(q0) {
            d.reset(quantise(&model, *q));
        }
        Self { model, n, diff }
    }

    pub fn model(&self) -> &SensorModel {
        &self.model
    }

    /// Measures the true state: writes the measured q and q̇.
    pub fn measure(
        &mut self,
        q: &[f64],
        qd: &[f64],
        q_meas: &mut JointArray,
        qd_meas: &mut JointArray,
    ) {
        for i in 0..self.n {
            match self.model {
                SensorModel::Ideal => {
                    q_meas[i] = q[i];
                    qd_meas[i] = qd[i];
                }
                SensorModel::Hall(_) => {
                    q_meas[i] = quantise(&self.model, q[i]);
                    qd_meas[i] = self.diff[i].update(q_meas[i]);
                }
            }
        }
    }
}

fn quantise(model: &SensorModel, q: f64) -> f64 {
    match model {
        SensorModel::Ideal => q,
        SensorModel::Hall(c) => (q / c.resolution_rad).round() * c.resolution_rad,
    }
}

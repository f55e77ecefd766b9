//! The paper's performance figures (Tables 7–9 and 12–14) from a recorded run.
//!
//! * **Convergence time** per joint: the first time after which |e| stays within the threshold
//!   until the end (0.5° for joints 1–2 and 1° for joints 3–4 by default, paper-notes item 13); `None`
//!   if the last sample is still outside.
//! * **Chattering index** |τ|max of eq. (31): max over t of |τ(t) − τ(t − t_p)|, t_p = 20 ms, over
//!   the whole run and over t ≥ 1 s.
//! * **Joint RMSE** (degrees), **terminal RMSE** per base axis and of the distance (mm), max |τ|
//!   and ∫τ² dt.
//!
//! The error is against the plant's *true* position, not the quantised measurement.

use serde::{Deserialize, Serialize};

use crate::closed_loop::Recording;

/// Thresholds and windows of the metrics.
#[derive(Debug, Clone, PartialEq)]
pub struct FiguresConfig {
    pub convergence_threshold_rad: Vec<f64>,
    pub chattering_window_s: f64,
    /// Start of the "after the transient" chattering figure.
    pub chattering_after_s: f64,
}

impl FiguresConfig {
    /// paper-notes item 13: 0.5° for the first two (shoulder) joints, 1° for the rest; t_p = 20 ms.
    pub fn paper(dof: usize) -> Self {
        Self {
            convergence_threshold_rad: (0..dof)
                .map(|i| {
                    if i < 2 {
                        0.5f64.to_radians()
                    } else {
                        1f64.to_radians()
                    }
                })
                .collect(),
            chattering_window_s: 0.02,
            chattering_after_s: 1.0,
        }
    }
}

/// Terminal RMSE per axis and of the distance, mm.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TerminalRmse {
    pub x: f64,
    pub y: f64,
    pub z: f64,
    pub distance: f64,
}

/// The figures of one run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Figures {
    pub convergence_s: Vec<Option<f64>>,
    pub chattering_nm: Vec<f64>,
    pub chattering_after_1s_nm: Vec<f64>,
    pub joint_rmse_deg: Vec<f64>,
    pub terminal_rmse_mm: TerminalRmse,
    pub max_abs_torque_nm: Vec<f64>,
    pub torque_squared_integral_nm2_s: Vec<f64>,
}

/// Computes the metrics of a recording. Panics if the recording is empty.
pub fn compute(rec: &Recording, cfg: &FiguresConfig) -> Figures {
    let n = rec.dof;
    let len = rec.t_s.len();
    assert!(len > 0, "empty recording");
    let h = rec.period_s;
    let lag = (cfg.chattering_window_s / h).round().max(1.0) as usize;
    let after = (cfg.chattering_after_s / h).round() as usize;
    let mut convergence_s = Vec::with_capacity(n);
    let mut chattering_nm = Vec::with_capacity(n);
    let mut chattering_after = Vec::with_capacity(n);
    let mut joint_rmse_deg = Vec::with_capacity(n);
    let mut max_abs = Vec::with_capacity(n);
    let mut tau_sq = Vec::with_capacity(n);
    for i in 0..n {
        let e = |k: usize| rec.q_d[k][i] - rec.q[k][i];
        let thr = cfg.convergence_threshold_rad[i];
        convergence_s.push(match (0..len).rev().find(|&k| e(k).abs() > thr) {
            None => Some(rec.t_s[0]),
            Some(k) if k + 1 < len => Some(rec.t_s[k + 1]),
            Some(_) => None,
        });
        let jump = |k: usize| (rec.tau_nm[k][i] - rec.tau_nm[k - lag][i]).abs();
        chattering_nm.push((lag..len).map(jump).fold(0.0, f64::max));
        chattering_after.push((lag.max(after)..len).map(jump).fold(0.0, f64::max));
        joint_rmse_deg.push(
            ((0..len).map(|k| e(k).powi(2)).sum::<f64>() / len as f64)
                .sqrt()
                .to_degrees(),
        );
        max_abs.push((0..len).map(|k| rec.tau_nm[k][i].abs()).fold(0.0, f64::max));
        tau_sq.push((0..len).map(|k| rec.tau_nm[k][i].powi(2)).sum::<f64>() * h);
    }
    let axis = |a: usize| {
        ((0..len)
            .map(|k| (rec.tip_m[k][a] - rec.tip_d_m[k][a]).powi(2))
            .sum::<f64>()
            / len as f64)
            .sqrt()
            * 1e3
    };
    let distance = ((0..len)
        .map(|k| {
            (0..3)
                .map(|a| (rec.tip_m[k][a] - rec.tip_d_m[k][a]).powi(2))
                .sum::<f64>()
        })
        .sum::<f64>()
        / len as f64)
        .sqrt()
        * 1e3;
    Figures {
        convergence_s,
        chattering_nm,
        chattering_after_1s_nm: chattering_after,
        joint_rmse_deg,
        terminal_rmse_mm: TerminalRmse {
            x: axis(0),
            y: axis(1),
            z: axis(2),
            distance,
        },
        max_abs_torque_nm: max_abs,
        torque_squared_integral_nm2_s: tau_sq,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn recording(e: &[f64], tau: &[f64]) -> Recording {
        let len = e.len();
        let mut rec = Recording {
            dof: 1,
            period_s: 0.01,
            ..Default::default()
        };
        for k in 0..len {
            let mut qd = [0.0; 7];
            qd[0] = e[k];
            let mut t = [0.0; 7];
            t[0] = tau[k];
            rec.t_s.push(k as f64 * 0.01);
            rec.q_d.push(qd);
            rec.q.push([0.0; 7]);
            rec.tau_nm.push(t);
            rec.tip_d_m.push([0.0, 0.0, 0.0]);
            rec.tip_m.push([0.003, 0.0, 0.004]);
        }
        rec
    }

    #[test]
    fn figures_on_a_hand_made_recording() {
        let e = [0.1, 0.05, 0.001, 0.02, 0.001, 0.0, 0.0];
        let tau = [0.0, 1.0, 3.0, 3.0, 2.0, 2.0, 2.0];
        let cfg = FiguresConfig {
            convergence_threshold_rad: vec![0.01],
            chattering_window_s: 0.02,
            chattering_after_s: 0.03,
        };
        let m = compute(&recording(&e, &tau), &cfg);
        // Last excursion above 0.01 at k = 3, so converged from t = 0.04.
        assert!((m.convergence_s[0].unwrap() - 0.04).abs() < 1e-12);
        // |τ(t) − τ(t − 20 ms)|: max is |3 − 0| at k = 2; from t = 30 ms on: |τ3 − τ1| = 2.
        assert_eq!(m.chattering_nm[0], 3.0);
        assert_eq!(m.chattering_after_1s_nm[0], 2.0);
        assert_eq!(m.max_abs_torque_nm[0], 3.0);
        assert!(
            (m.torque_squared_integral_nm2_s[0] - (1.0 + 9.0 + 9.0 + 4.0 * 3.0) * 0.01).abs()
                < 1e-12
        );
        let rmse = (e.iter().map(|x| x * x).sum::<f64>() / 7.0)
            .sqrt()
            .to_degrees();
        assert!((m.joint_rmse_deg[0] - rmse).abs() < 1e-12);
        assert!(
            (m.terminal_rmse_mm.x - 3.0).abs() < 1e-9
                && (m.terminal_rmse_mm.distance - 5.0).abs() < 1e-9
        );
        assert_eq!(m.terminal_rmse_mm.y, 0.0);
    }

    #[test]
    fn never_converged_is_none_and_always_within_is_zero() {
        let cfg = FiguresConfig {
            convergence_threshold_rad: vec![0.01],
            chattering_window_s: 0.01,
            chattering_after_s: 0.0,
        };
        let m = compute(&recording(&[0.0, 0.0, 0.5], &[0.0; 3]), &cfg);
        assert_eq!(m.convergence_s[0], None);
        let m = compute(&recording(&[0.0, 0.001, 0.0], &[0.0; 3]), &cfg);
        assert_eq!(m.convergence_s[0], Some(0.0));
    }
}

//! Per-joint gains of the three controllers, the paper's presets, validation and the stability
//! check of Section 4.
//!
//! Names follow the equations, with paper-notes items 2–4 applied: the tables' ρ2 is ρ3 of eqs. (10),
//! (14), (30) (the gain of ∫ sgn(s) dt); the tables' k0 for FONTSM and FONTSM-STA is k of eqs.
//! (29)/(30); FONTSM's exponent b is not given and defaults to 0.5.

use std::fmt;

use thiserror::Error;

/// FONTSM, eq. (29): τ = M(q̈_d + k·D^λ[sig(e)^α] + k2·sig(s)^b + k1·s) + C + G,
/// s = ė + k·D^(λ−1)[sig(e)^α].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FontsmGains {
    pub k: f64,
    pub alpha: f64,
    pub lambda: f64,
    pub k1: f64,
    pub k2: f64,
    pub b: f64,
}

/// FONTSM-STA, eq. (30): τ = M(q̈_d + k·D^λ[sig(e)^α] + ρ1|s|^½ sgn(s) + ρ3∫sgn(s)dt) + C + G.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FontsmStaGains {
    pub k: f64,
    pub alpha: f64,
    pub lambda: f64,
    pub rho1: f64,
    pub rho3: f64,
}

/// DFONTSM-STA, eqs. (8), (9), (14): the manifold gain k* = k0 / (δ0 + ρ0·δ0·e^(−ακ|e|)).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DfontsmStaGains {
    pub k0: f64,
    pub delta0: f64,
    pub rho0: f64,
    pub alpha_kappa: f64,
    pub alpha: f64,
    pub lambda: f64,
    pub rho1: f64,
    pub rho3: f64,
}

/// Which controller, with its per-joint gains.
#[derive(Debug, Clone, PartialEq)]
pub enum ControllerGains {
    Fontsm(Vec<FontsmGains>),
    FontsmSta(Vec<FontsmStaGains>),
    DfontsmSta(Vec<DfontsmStaGains>),
}

/// The three controllers, by name.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum ControllerKind {
    Fontsm,
    FontsmSta,
    DfontsmSta,
}

impl ControllerKind {
    pub const ALL: [ControllerKind; 3] = [
        ControllerKind::DfontsmSta,
        ControllerKind::FontsmSta,
        ControllerKind::Fontsm,
    ];

    /// `fontsm`, `fontsm_sta`, `dfontsm_sta`.
    pub fn id(&self) -> &'static str {
        match self {
            ControllerKind::Fontsm => "fontsm",
            ControllerKind::FontsmSta => "fontsm_sta",
            ControllerKind::DfontsmSta => "dfontsm_sta",
        }
    }

    /// As the paper writes it.
    pub fn label(&self) -> &'static str {
        match self {
            ControllerKind::Fontsm => "FONTSM",
            ControllerKind::FontsmSta => "FONTSM-STA",
            ControllerKind::DfontsmSta => "DFONTSM-STA",
        }
    }

    pub fn by_id(id: &str) -> Option<Self> {
        Self::ALL
            .into_iter()
            .find(|k| k.id() == id || k.label().eq_ignore_ascii_case(id))
    }
}

/// A gain was refused. `field` is a path such as `joint[2].rho1`.
#[derive(Debug, Clone, PartialEq, Error)]
#[error("{field}: {reason}")]
pub struct GainError {
    pub field: String,
    pub reason: String,
}

/// The sufficient stability condition of Section 4 does not hold for a joint (paper-notes item 5).
/// A warning only: the condition is sufficient, not necessary, and the paper's own simulation
/// gains break it.
#[derive(Debug, Clone, PartialEq)]
pub struct StabilityWarning {
    /// 0-based (its message numbers joints from 1, as the tables do).
    pub joint: usize,
    pub rho1: f64,
    pub rho3: f64,
    /// The least ρ3 the condition asks for (infinite when ρ1 ≤ 2).
    pub rho3_bound: f64,
    pub delta_epsilon: f64,
}

impl fmt::Display for StabilityWarning {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        if self.rho1 <= 2.0 {
            write!(
                f,
                "joint {}: ρ1 = {:.4} ≤ 2 breaks the sufficient stability condition of Section 4 \
                 (ρ1 > 2); the controller runs as configured",
                self.joint + 1,
                self.rho1
            )
        } else {
            write!(
                f,
                "joint {}: ρ3 = {:.4} ≤ {:.3}, the bound of the sufficient stability condition of \
                 Section 4 for ρ1 = {:.4} and δε = {}; the controller runs as configured",
                self.joint + 1,
                self.rho3,
                self.rho3_bound,
                self.rho1,
                self.delta_epsilon
            )
        }
    }
}

/// The least ρ3 of Section 4's condition: (ρ1³ + 4δε²(ρ1 − 2)) / (4(ρ1² − 2ρ1)), for ρ1 > 2.
pub fn rho3_bound(rho1: f64, delta_epsilon: f64) -> f64 {
    if rho1 <= 2.0 {
        return f64::INFINITY;
    }
    (rho1.powi(3) + 4.0 * delta_epsilon * delta_epsilon * (rho1 - 2.0))
        / (4.0 * (rho1 * rho1 - 2.0 * rho1))
}

fn positive(joint: usize, name: &str, v: f64) -> Result<(), GainError> {
    if v.is_finite() && v > 0.0 {
        Ok(())
    } else {
        Err(GainError {
            field: format!("joint[{joint}].{name}"),
            reason: format!("must be a finite number > 0, got {v}"),
        })
    }
}

fn open_unit(joint: usize, name: &str, v: f64) -> Result<(), GainError> {
    if v > 0.0 && v < 1.0 {
        Ok(())
    } else {
        Err(GainError {
            field: format!("joint[{joint}].{name}"),
            reason: format!("must be in (0, 1), got {v}"),
        })
    }
}

impl ControllerGains {
    pub fn kind(&self) -> ControllerKind {
        match self {
            ControllerGains::Fontsm(_) => ControllerKind::Fontsm,
            ControllerGains::FontsmSta(_) => ControllerKind::FontsmSta,
            ControllerGains::DfontsmSta(_) => ControllerKind::DfontsmSta,
        }
    }

    /// The gains' names, as the proto and spec files spell them, and one row of values per
    /// joint in that order (for tables, reports and gain files).
    pub fn table(&self) -> (&'static [&'static str], Vec<Vec<f64>>) {
        match self {
            ControllerGains::Fontsm(js) => (
                &["k", "alpha", "lambda", "k1", "k2", "b"],
                js.iter()
                    .map(|g| vec![g.k, g.alpha, g.lambda, g.k1, g.k2, g.b])
                    .collect(),
            ),
            ControllerGains::FontsmSta(js) => (
                &["k", "alpha", "lambda", "rho1", "rho3"],
                js.iter()
                    .map(|g| vec![g.k, g.alpha, g.lambda, g.rho1, g.rho3])
                    .collect(),
            ),
            ControllerGains::DfontsmSta(js) => (
                &[
                    "k0",
                    "delta0",
                    "rho0",
                    "alpha_kappa",
                    "alpha",
                    "lambda",
                    "rho1",
                    "rho3",
                ],
                js.iter()
                    .map(|g| {
                        vec![
                            g.k0,
                            g.delta0,
                            g.rho0,
                            g.alpha_kappa,
                            g.alpha,
                            g.lambda,
                            g.rho1,
                            g.rho3,
                        ]
                    })
                    .collect(),
            ),
        }
    }

    pub fn dof(&self) -> usize {
        match self {
            ControllerGains::Fontsm(g) => g.len(),
            ControllerGains::FontsmSta(g) => g.len(),
            ControllerGains::DfontsmSta(g) => g.len(),
        }
    }

    /// Checks every gain against the paper's ranges (0 < α, λ, b < 1; δ0 ∈ (0, 1); the rest
    /// finite and > 0) and the joint count.
    pub fn validate(&self, dof: usize) -> Result<(), GainError> {
        if self.dof() != dof {
            return Err(GainError {
                field: "joint".into(),
                reason: format!("gains for {} joints, the arm has {dof}", self.dof()),
            });
        }
        match self {
            ControllerGains::Fontsm(gs) => {
                for (j, g) in gs.iter().enumerate() {
                    positive(j, "k", g.k)?;
                    open_unit(j, "alpha", g.alpha)?;
                    open_unit(j, "lambda", g.lambda)?;
                    positive(j, "k1", g.k1)?;
                    positive(j, "k2", g.k2)?;
                    open_unit(j, "b", g.b)?;
                }
            }
            ControllerGains::FontsmSta(gs) => {
                for (j, g) in gs.iter().enumerate() {
                    positive(j, "k", g.k)?;
                    open_unit(j, "alpha", g.alpha)?;
                    open_unit(j, "lambda", g.lambda)?;
                    positive(j, "rho1", g.rho1)?;
                    positive(j, "rho3", g.rho3)?;
                }
            }
            ControllerGains::DfontsmSta(gs) => {
                for (j, g) in gs.iter().enumerate() {
                    positive(j, "k0", g.k0)?;
                    open_unit(j, "delta0", g.delta0)?;
                    positive(j, "rho0", g.rho0)?;
                    positive(j, "alpha_kappa", g.alpha_kappa)?;
                    open_unit(j, "alpha", g.alpha)?;
                    open_unit(j, "lambda", g.lambda)?;
                    positive(j, "rho1", g.rho1)?;
                    positive(j, "rho3", g.rho3)?;
                }
            }
        }
        Ok(())
    }

    /// Section 4's sufficient condition per joint, for the super-twisting controllers (FONTSM has
    /// no ρ1, ρ3 and gets no warning). `delta_epsilon` bounds |dε/dt| (0 when unknown).
    pub fn stability_warnings(&self, delta_epsilon: f64) -> Vec<StabilityWarning> {
        let pairs: Vec<(f64, f64)> = match self {
            ControllerGains::Fontsm(_) => Vec::new(),
            ControllerGains::FontsmSta(g) => g.iter().map(|g| (g.rho1, g.rho3)).collect(),
            ControllerGains::DfontsmSta(g) => g.iter().map(|g| (g.rho1, g.rho3)).collect(),
        };
        pairs
            .into_iter()
            .enumerate()
            .filter_map(|(joint, (rho1, rho3))| {
                let bound = rho3_bound(rho1, delta_epsilon);
                (rho1 <= 2.0 || rho3 <= bound).then_some(StabilityWarning {
                    joint,
                    rho1,
                    rho3,
                    rho3_bound: bound,
                    delta_epsilon,
                })
            })
            .collect()
    }

    /// Names of the gain presets.
    pub const PRESETS: &'static [&'static str] = &["paper-sim", "paper-experiment"];

    /// `paper-sim` (Tables 5 and 6) or `paper-experiment` (Tables 10 and 11) for a 4-joint arm,
    /// with FONTSM's b = 0.5 (paper-notes item 4).
    pub fn preset(kind: ControllerKind, name: &str) -> Option<Self> {
        let sim = match name {
            "paper-sim" => true,
            "paper-experiment" => false,
            _ => return None,
        };
        let (alpha, lambda) = (0.8, 0.9);
        Some(match kind {
            ControllerKind::DfontsmSta => {
                // Table 5 / Table 10: ρ1, ρ2(=ρ3), ακ, δ0, k0, α, λ, ρ0.
                let rows: [(f64, f64, f64, f64, f64, f64); 4] = if sim {
                    [
                        (40.0, 4.0, 0.1, 2.0, 2.0, 1.0),
                        (40.0, 4.0, 0.1, 2.0, 2.0, 1.0),
                        (70.0, 4.0, 0.1, 2.0, 0.8, 1.0),
                        (70.0, 4.0, 0.1, 2.0, 0.8, 1.0),
                    ]
                } else {
                    [
                        (6.0, 6.0, 0.05, 1.0, 1.0, 1.0),
                        (6.0, 6.0, 0.05, 1.0, 1.0, 1.0),
                        (3.0, 3.0, 0.05, 1.0, 2.0, 1.0),
                        (3.0, 3.0, 0.05, 1.0, 2.0, 1.0),
                    ]
                };
                ControllerGains::DfontsmSta(
                    rows.iter()
                        .map(
                            |&(rho1, rho3, delta0, k0, rho0, alpha_kappa)| DfontsmStaGains {
                                k0,
                                delta0,
                                rho0,
                                alpha_kappa,
                                alpha,
                                lambda,
                                rho1,
                                rho3,
                            },
                        )
                        .collect(),
                )
            }
            ControllerKind::FontsmSta | ControllerKind::Fontsm => {
                // Table 6 / Table 11: k1, ρ1, k2, ρ2(=ρ3), k0(=k), α, λ.
                let rows: [(f64, f64, f64, f64, f64); 4] = if sim {
                    [
                        (60.0, 40.0, 6.0, 4.0, 1.0),
                        (60.0, 40.0, 6.0, 4.0, 1.0),
                        (80.0, 70.0, 6.0, 4.0, 4.0),
                        (80.0, 70.0, 6.0, 4.0, 4.0),
                    ]
                } else {
                    [
                        (9.5, 6.0, 6.0, 6.0, 15.0),
                        (9.5, 6.0, 6.0, 6.0, 15.0),
                        (6.5, 3.0, 3.0, 3.0, 15.0),
                        (6.5, 3.0, 3.0, 3.0, 15.0),
                    ]
                };
                if kind == ControllerKind::Fontsm {
                    ControllerGains::Fontsm(
                        rows.iter()
                            .map(|&(k1, _, k2, _, k)| FontsmGains {
                                k,
                                alpha,
                                lambda,
                                k1,
                                k2,
                                b: 0.5,
                            })
                            .collect(),
                    )
                } else {
                    ControllerGains::FontsmSta(
                        rows.iter()
                            .map(|&(_, rho1, _, rho3, k)| FontsmStaGains {
                                k,
                                alpha,
                                lambda,
                                rho1,
                                rho3,
                            })
                            .collect(),
                    )
                }
            }
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn presets_are_valid_and_read_the_tables() {
        for kind in ControllerKind::ALL {
            for name in ControllerGains::PRESETS {
                let g = ControllerGains::preset(kind, name).unwrap();
                g.validate(4).unwrap();
                assert_eq!(g.kind(), kind);
            }
        }
        let ControllerGains::DfontsmSta(d) =
            ControllerGains::preset(ControllerKind::DfontsmSta, "paper-sim").unwrap()
        else {
            unreachable!()
        };
        assert_eq!(
            (d[2].rho1, d[2].rho3, d[2].rho0, d[0].k0, d[0].delta0),
            (70.0, 4.0, 0.8, 2.0, 0.1)
        );
        let ControllerGains::Fontsm(f) =
            ControllerGains::preset(ControllerKind::Fontsm, "paper-experiment").unwrap()
        else {
            unreachable!()
        };
        assert_eq!((f[0].k, f[0].k1, f[2].k2, f[3].b), (15.0, 9.5, 3.0, 0.5));
    }

    #[test]
    fn stability_warnings_match_notes_item_5() {
        // Simulation gains break the condition: ρ3 > 10.5 (ρ1 = 40) and > 18.0 (ρ1 = 70) needed.
        let sim = ControllerGains::preset(ControllerKind::DfontsmSta, "paper-sim").unwrap();
        let w = sim.stability_warnings(0.0);
        assert_eq!(w.len(), 4);
        assert!((w[0].rho3_bound - 10.526).abs() < 1e-3 && (w[2].rho3_bound - 18.015).abs() < 1e-3);
        // Joints are numbered from 1, as in the tables.
        assert!(w[0]
            .to_string()
            .starts_with("joint 1: ρ3 = 4.0000 ≤ 10.526"));
        // The experiment gains satisfy it.
        let exp = ControllerGains::preset(ControllerKind::FontsmSta, "paper-experiment").unwrap();
        assert!(exp.stability_warnings(0.0).is_empty());
        assert!(ControllerGains::preset(ControllerKind::Fontsm, "paper-sim")
            .unwrap()
            .stability_warnings(0.0)
            .is_empty());
    }

    #[test]
    fn validation_names_the_joint_and_the_gain() {
        let mut g = ControllerGains::preset(ControllerKind::DfontsmSta, "paper-sim").unwrap();
        if let ControllerGains::DfontsmSta(v) = &mut g {
            v[2].delta0 = 1.0;
        }
        assert_eq!(g.validate(4).unwrap_err().field, "joint[2].delta0");
        if let ControllerGains::DfontsmSta(v) = &mut g {
            v[2].delta0 = 0.1;
            v[1].rho1 = f64::NAN;
        }
        assert_eq!(g.validate(4).unwrap_err().field, "joint[1].rho1");
        assert_eq!(g.validate(3).unwrap_err().field, "joint");
    }
}

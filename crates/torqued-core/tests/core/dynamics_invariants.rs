//! Dynamics tests that cannot be wrong: physical invariants, identities between the algorithms,
//! and golden values from Pinocchio (an independent implementation, tools/golden_pinocchio.py).

use nalgebra::Vector3;
use torqued_core::dynamics::{self, Workspace};
use torqued_core::kinematics;
use torqued_core::linalg::JointMatrix;
use torqued_core::model::ArmModel;

/// A small deterministic generator (xorshift), so the tests need no extra crate.
struct Rng(u64);
impl Rng {
    fn uniform(&mut self, lo: f64, hi: f64) -> f64 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        lo + (hi - lo) * ((self.0 >> 11) as f64 / (1u64 << 53) as f64)
    }
    fn vec4(&mut self, r: f64) -> [f64; 4] {
        [0; 4].map(|_| self.uniform(-r, r))
    }
}

fn mass(arm: &ArmModel, ws: &mut Workspace, q: &[f64]) -> JointMatrix {
    *dynamics::crba(arm, ws, q)
}

#[test]
fn mass_matrix_is_symmetric_positive_definite_over_random_q() {
    let arm = ArmModel::paper_arm();
    let mut ws = Workspace::new(&arm);
    let mut rng = Rng(7);
    for _ in 0..500 {
        let q = rng.vec4(std::f64::consts::PI);
        let m = mass(&arm, &mut ws, &q);
        let mut na = nalgebra::Matrix4::zeros();
        for i in 0..4 {
            for j in 0..4 {
                assert!((m.get(i, j) - m.get(j, i)).abs() < 1e-15);
                na[(i, j)] = m.get(i, j);
            }
        }
        let eig = na.symmetric_eigenvalues();
        assert!(eig.min() > 0.0, "M not PD at {q:?}: {eig}");
    }
}

#[test]
fn rnea_at_rest_is_gravity_and_splits_into_m_qdd_plus_c_plus_g() {
    let arm = ArmModel::paper_arm();
    let mut ws = Workspace::new(&arm);
    let mut rng = Rng(11);
    for _ in 0..200 {
        let (q, qd, qdd) = (rng.vec4(3.0), rng.vec4(3.0), rng.vec4(10.0));
        let (mut tau, mut g, mut c, mut g0) = ([0.0; 4], [0.0; 4], [0.0; 4], [0.0; 4]);
        dynamics::rnea(&arm, &mut ws, &q, &[0.0; 4], &[0.0; 4], &mut g0);
        dynamics::gravity(&arm, &mut ws, &q, &mut g);
        assert_eq!(g, g0);
        dynamics::bias(&arm, &mut ws, &q, &qd, &mut c);
        dynamics::rnea(&arm, &mut ws, &q, &qd, &qdd, &mut tau);
        let m = mass(&arm, &mut ws, &q);
        let mut mq = [0.0; 4];
        m.mul_vec(&qdd, &mut mq);
        for i in 0..4 {
            let split = mq[i] + c[i] + g[i];
            assert!(
                (tau[i] - split).abs() < 1e-10 * (1.0 + tau[i].abs()),
                "joint {i}"
            );
        }
    }
}

#[test]
fn mass_matrix_column_by_column_from_rnea_equals_crba() {
    let arm = ArmModel::paper_arm();
    let mut ws = Workspace::new(&arm);
    let mut rng = Rng(5);
    for _ in 0..100 {
        let q = rng.vec4(3.0);
        let mut g = [0.0; 4];
        dynamics::gravity(&arm, &mut ws, &q, &mut g);
        let m = mass(&arm, &mut ws, &q);
        for j in 0..4 {
            let mut e = [0.0; 4];
            e[j] = 1.0;
            let mut col = [0.0; 4];
            dynamics::rnea(&arm, &mut ws, &q, &[0.0; 4], &e, &mut col);
            for i in 0..4 {
                assert!((col[i] - g[i] - m.get(i, j)).abs() < 1e-12, "M[{i}][{j}]");
            }
        }
    }
}

#[test]
fn mdot_minus_two_c_is_skew_along_qd() {
    // q̇ᵀ(Ṁ − 2C)q̇ = 0, with Ṁ = dM/dt along q̇ by central differences and q̇ᵀCq̇ = q̇ᵀc(q, q̇).
    let arm = ArmModel::paper_arm();
    let mut ws = Workspace::new(&arm);
    let mut rng = Rng(3);
    for _ in 0..100 {
        let (q, qd) = (rng.vec4(3.0), rng.vec4(2.0));
        let h = 1e-6;
        let qp: Vec<f64> = (0..4).map(|i| q[i] + h * qd[i]).collect();
        let qm: Vec<f64> = (0..4).map(|i| q[i] - h * qd[i]).collect();
        let (mp, mm) = (mass(&arm, &mut ws, &qp), mass(&arm, &mut ws, &qm));
        let mut c = [0.0; 4];
        dynamics::bias(&arm, &mut ws, &q, &qd, &mut c);
        let mut quad = 0.0;
        let mut scale = 0.0;
        for i in 0..4 {
            for j in 0..4 {
                let mdot = (mp.get(i, j) - mm.get(i, j)) / (2.0 * h);
                quad += qd[i] * mdot * qd[j];
                scale += (qd[i] * mdot * qd[j]).abs();
            }
            quad -= 2.0 * qd[i] * c[i];
        }
        assert!(
            quad.abs() < 1e-6 * (1.0 + scale),
            "q̇ᵀ(Ṁ−2C)q̇ = {quad} at {q:?}"
        );
    }
}

#[test]
fn mass_and_nonlinear_effects_agree_with_the_separate_algorithms() {
    let arm = ArmModel::paper_arm();
    let mut ws = Workspace::new(&arm);
    let mut rng = Rng(17);
    for _ in 0..50 {
        let (q, qd) = (rng.vec4(3.0), rng.vec4(3.0));
        let (mut nle, mut nle_sep) = ([0.0; 4], [0.0; 4]);
        let both = *dynamics::mass_and_nonlinear_effects(&arm, &mut ws, &q, &qd, &mut nle);
        dynamics::nonlinear_effects(&arm, &mut ws, &q, &qd, &mut nle_sep);
        assert_eq!(nle, nle_sep);
        assert_eq!(both, mass(&arm, &mut ws, &q));
    }
}

#[test]
fn forward_dynamics_inverts_rnea() {
    let arm = ArmModel::paper_arm();
    let mut ws = Workspace::new(&arm);
    let mut rng = Rng(9);
    for _ in 0..100 {
        let (q, qd, tau) = (rng.vec4(3.0), rng.vec4(3.0), rng.vec4(20.0));
        let mut qdd = [0.0; 4];
        dynamics::forward_dynamics(&arm, &mut ws, &q, &qd, &tau, &mut qdd).unwrap();
        let mut back = [0.0; 4];
        dynamics::rnea(&arm, &mut ws, &q, &qd, &qdd, &mut back);
        for i in 0..4 {
            assert!(
                (back[i] - tau[i]).abs() < 1e-9,
                "joint {i}: {} vs {}",
                back[i],
                tau[i]
            );
        }
    }
}

#[test]
fn terminal_point_at_zero_is_0754_0_0() {
    let arm = ArmModel::paper_arm();
    let mut ws = Workspace::new(&arm);
    let tip = kinematics::terminal_point(&arm, &mut ws, &[0.0; 4]);
    assert!(
        (tip - Vector3::new(0.754, 0.0, 0.0)).norm() < 1e-12,
        "{tip}"
    );
}

#[test]
fn gravity_is_the_gradient_of_potential_energy() {
    // g(q) = ∂V/∂q with V = −Σ m_k gᵀ c_k(q): checks gravity independently of the recursion.
    let arm = ArmModel::paper_arm();
    let mut ws = Workspace::new(&arm);
    let potential = |ws: &mut Workspace, q: &[f64]| {
        kinematics::forward_kinematics(&arm, ws, q);
        (0..4)
            .map(|k| {
                let pose = kinematics::frame_pose(ws, k);
                let link = &arm.joints()[k].link;
                let c = pose.origin_m + pose.rotation * link.com_m;
                -link.mass_kg * arm.gravity_m_s2().dot(&c)
            })
            .sum::<f64>()
    };
    let mut rng = Rng(13);
    for _ in 0..50 {
        let q = rng.vec4(3.0);
        let mut g = [0.0; 4];
        dynamics::gravity(&arm, &mut ws, &q, &mut g);
        for j in 0..4 {
            let (mut qp, mut qm) = (q, q);
            qp[j] += 1e-6;
            qm[j] -= 1e-6;
            let d = (potential(&mut ws, &qp) - potential(&mut ws, &qm)) / 2e-6;
            assert!((d - g[j]).abs() < 1e-6, "joint {j}: {d} vs {}", g[j]);
        }
    }
}

#[derive(serde::Deserialize)]
struct Golden {
    cases: Vec<GoldenCase>,
}
#[derive(serde::Deserialize)]
#[allow(non_snake_case)]
struct GoldenCase {
    q: Vec<f64>,
    qd: Vec<f64>,
    qdd: Vec<f64>,
    M: Vec<Vec<f64>>,
    nle: Vec<f64>,
    g: Vec<f64>,
    tau: Vec<f64>,
    tip_m: Vec<f64>,
}

#[test]
fn matches_pinocchio_golden_values() {
    let text = include_str!("../data/pinocchio_golden.json");
    let golden: Golden = serde_json::from_str(text).unwrap();
    assert!(golden.cases.len() >= 20);
    let arm = ArmModel::paper_arm();
    let mut ws = Workspace::new(&arm);
    let close = |a: f64, b: f64, what: &str| {
        assert!(
            (a - b).abs() < 1e-10 * (1.0 + b.abs()),
            "{what}: torqued {a} vs pinocchio {b}"
        );
    };
    for c in &golden.cases {
        let m = mass(&arm, &mut ws, &c.q);
        for i in 0..4 {
            for j in 0..4 {
                close(m.get(i, j), c.M[i][j], "M");
            }
        }
        let (mut nle, mut g, mut tau) = ([0.0; 4], [0.0; 4], [0.0; 4]);
        dynamics::nonlinear_effects(&arm, &mut ws, &c.q, &c.qd, &mut nle);
        dynamics::gravity(&arm, &mut ws, &c.q, &mut g);
        dynamics::rnea(&arm, &mut ws, &c.q, &c.qd, &c.qdd, &mut tau);
        for i in 0..4 {
            close(nle[i], c.nle[i], "c+g");
            close(g[i], c.g[i], "g");
            close(tau[i], c.tau[i], "tau");
        }
        let tip = kinematics::terminal_point(&arm, &mut ws, &c.q);
        for k in 0..3 {
            close(tip[k], c.tip_m[k], "tip");
        }
    }
}

//! Rigid-body dynamics of a modified-D-H arm, named as robotics engineers know the algorithms:
//! [`rnea`] (inverse dynamics), [`crba`] (mass matrix), [`bias`] (c(q, q̇) = C(q, q̇)·q̇),
//! [`gravity`] (g(q)), [`nonlinear_effects`] (c + g), [`mass_and_nonlinear_effects`] (both in one
//! pass), [`forward_dynamics`] (CRBA + Cholesky) and
//! [`friction_torque`] (eq. 2).
//!
//! The equation of motion is eq. (1) of the paper: `M(q)·q̈ + c(q, q̇) + g(q) + f(q̇) = τ`.
//! Every function takes a [`Workspace`] that holds all intermediate values, so no call allocates;
//! slices are joint-space vectors of length `model.dof()` (a mismatch is a programming error and
//! panics: validate at the boundary).
//!
//! ```
//! use torqued_core::{dynamics::{self, Workspace}, model::ArmModel};
//! let arm = ArmModel::paper_arm();
//! let mut ws = Workspace::new(&arm);
//! let mut g = [0.0; 4];
//! dynamics::gravity(&arm, &mut ws, &[0.0; 4], &mut g);
//! let mut tau = [0.0; 4];
//! dynamics::rnea(&arm, &mut ws, &[0.0; 4], &[0.0; 4], &[0.0; 4], &mut tau);
//! assert_eq!(g, tau);
//! ```

use nalgebra::{Matrix3, Vector3};

use crate::linalg::{JointArray, JointMatrix, NotPositiveDefinite};
use crate::model::{ArmModel, DhRow, MAX_JOINTS};

/// Scratch space for one computation at a time (Pinocchio's `Data`). Create one per model and
/// reuse it: every algorithm here overwrites what it needs.
#[derive(Debug, Clone)]
pub struct Workspace {
    pub(crate) n: usize,
    /// ^{i−1}R_i for the current q.
    pub(crate) rot: [DhRotation; MAX_JOINTS],
    /// ^{i−1}p_i: origin of frame i in frame i−1 (depends only on the D-H row).
    pub(crate) pos: [Vector3<f64>; MAX_JOINTS],
    /// pos[i] == 0 (no D-H offset): the lever-arm terms vanish.
    pos_is_zero: [bool; MAX_JOINTS],
    /// Each link's own inertia about its frame origin (constant): I_c + m(|c|²E − c·cᵀ).
    link_inertia_origin: [Matrix3<f64>; MAX_JOINTS],
    /// (sin α_{i−1}, cos α_{i−1}) per joint: constant, so computed once.
    alpha_sin_cos: [(f64, f64); MAX_JOINTS],
    /// Tool frame relative to the last joint frame.
    pub(crate) tool_rot: Matrix3<f64>,
    pub(crate) tool_pos: Vector3<f64>,
    // RNEA scratch, each in its own link frame.
    force: [Vector3<f64>; MAX_JOINTS],
    moment: [Vector3<f64>; MAX_JOINTS],
    /// World (base-frame) rotation and origin of frames 1..n, then the tool frame at index n.
    pub(crate) world_rot: [Matrix3<f64>; MAX_JOINTS + 1],
    pub(crate) world_pos: [Vector3<f64>; MAX_JOINTS + 1],
    // CRBA composites of bodies i..n in frame i: mass, first moment m·c, inertia about the origin.
    comp_mass: [f64; MAX_JOINTS],
    comp_com: [Vector3<f64>; MAX_JOINTS],
    comp_inertia: [Matrix3<f64>; MAX_JOINTS],
    /// The mass matrix left by the last [`crba`] or [`forward_dynamics`] call.
    pub mass: JointMatrix,
    chol: JointMatrix,
    tmp: JointArray,
}

impl Workspace {
    pub fn new(model: &ArmModel) -> Self {
        let n = model.dof();
        let mut pos = [Vector3::zeros(); MAX_JOINTS];
        let mut alpha_sin_cos = [(0.0, 1.0); MAX_JOINTS];
        for ((p, sc), j) in pos.iter_mut().zip(&mut alpha_sin_cos).zip(model.joints()) {
            *p = dh_origin(&j.dh);
            *sc = j.dh.alpha_rad.sin_cos();
        }
        let tool = model.tool();
        let mut pos_is_zero = [true; MAX_JOINTS];
        let mut link_inertia_origin = [Matrix3::zeros(); MAX_JOINTS];
        for (i, j) in model.joints().iter().enumerate() {
            pos_is_zero[i] = pos[i] == Vector3::zeros();
            let l = &j.link;
            link_inertia_origin[i] = l.inertia_kg_m2 + parallel_axis(&l.com_m) * l.mass_kg;
        }
        Self {
            n,
            rot: [DhRotation::IDENTITY; MAX_JOINTS],
            pos,
            pos_is_zero,
            link_inertia_origin,
            alpha_sin_cos,
            tool_rot: DhRotation::new(tool.alpha_rad.sin_cos(), tool.theta_offset_rad).matrix(),
            tool_pos: dh_origin(tool),
            force: [Vector3::zeros(); MAX_JOINTS],
            moment: [Vector3::zeros(); MAX_JOINTS],
            world_rot: [Matrix3::identity(); MAX_JOINTS + 1],
            world_pos: [Vector3::zeros(); MAX_JOINTS + 1],
            comp_mass: [0.0; MAX_JOINTS],
            comp_com: [Vector3::zeros(); MAX_JOINTS],
            comp_inertia: [Matrix3::zeros(); MAX_JOINTS],
            mass: JointMatrix::zeros(n),
            chol: JointMatrix::zeros(n),
            tmp: [0.0; MAX_JOINTS],
        }
    }

    /// Recomputes ^{i−1}R_i from q (one sin/cos pair per joint).
    pub(crate) fn update_joint_rotations(&mut self, model: &ArmModel, q: &[f64]) {
        assert_eq!(
            q.len(),
            self.n,
            "q has {} entries, the model {} joints",
            q.len(),
            self.n
        );
        for (i, j) in model.joints().iter().enumerate() {
            self.rot[i] = DhRotation::new(self.alpha_sin_cos[i], q[i] + j.dh.theta_offset_rad);
        }
    }
}

/// ^{i−1}R_i = RotX(α)·RotZ(θ) kept as its two planar rotations: applying it costs 8
/// multiplications instead of a general 3 × 3 product's 9 plus 6 additions.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct DhRotation {
    sa: f64,
    ca: f64,
    st: f64,
    ct: f64,
}

impl DhRotation {
    const IDENTITY: Self = Self {
        sa: 0.0,
        ca: 1.0,
        st: 0.0,
        ct: 1.0,
    };

    fn new((sa, ca): (f64, f64), theta: f64) -> Self {
        let (st, ct) = theta.sin_cos();
        Self { sa, ca, st, ct }
    }

    /// R·v = RotX(α)·(RotZ(θ)·v).
    #[inline(always)]
    fn apply(&self, v: &Vector3<f64>) -> Vector3<f64> {
        let (ux, uy) = (self.ct * v.x - self.st * v.y, self.st * v.x + self.ct * v.y);
        Vector3::new(
            ux,
            self.ca * uy - self.sa * v.z,
            self.sa * uy + self.ca * v.z,
        )
    }

    /// Rᵀ·v = RotZ(θ)ᵀ·(RotX(α)ᵀ·v).
    #[inline(always)]
    fn apply_t(&self, v: &Vector3<f64>) -> Vector3<f64> {
        let (uy, uz) = (self.ca * v.y + self.sa * v.z, self.ca * v.z - self.sa * v.y);
        Vector3::new(
            self.ct * v.x + self.st * uy,
            self.ct * uy - self.st * v.x,
            uz,
        )
    }

    /// R·S·Rᵀ for a symmetric S: A = R·S column by column, then R·Aᵀ (= (A·Rᵀ)ᵀ = A·Rᵀ, since
    /// the result is symmetric).
    fn conjugate_symmetric(&self, s: &Matrix3<f64>) -> Matrix3<f64> {
        let a = Matrix3::from_columns(&[
            self.apply(&s.column(0).into_owned()),
            self.apply(&s.column(1).into_owned()),
            self.apply(&s.column(2).into_owned()),
        ]);
        Matrix3::from_columns(&[
            self.apply(&a.row(0).transpose()),
            self.apply(&a.row(1).transpose()),
            self.apply(&a.row(2).transpose()),
        ])
    }

    fn matrix(&self) -> Matrix3<f64> {
        let (sa, ca, st, ct) = (self.sa, self.ca, self.st, self.ct);
        Matrix3::new(ct, -st, 0.0, ca * st, ca * ct, -sa, sa * st, sa * ct, ca)
    }
}

/// TransX(a) then RotX(α)·TransZ(d): the origin of frame i in frame i−1.
pub(crate) fn dh_origin(dh: &DhRow) -> Vector3<f64> {
    let (sa, ca) = dh.alpha_rad.sin_cos();
    Vector3::new(dh.a_m, -sa * dh.d_m, ca * dh.d_m)
}

fn check_len(ws: &Workspace, name: &str, v: &[f64]) {
    assert_eq!(
        v.len(),
        ws.n,
        "{name} has {} entries, the model {} joints",
        v.len(),
        ws.n
    );
}

/// The recursive Newton–Euler algorithm with an explicit gravity vector; the joint rotations in
/// `ws` must be current.
fn rnea_with_gravity(
    model: &ArmModel,
    ws: &mut Workspace,
    qd: &[f64],
    qdd: &[f64],
    gravity: Vector3<f64>,
    tau: &mut [f64],
) {
    let n = ws.n;
    // Gravity enters as an upward acceleration of the base (Craig's trick).
    let mut omega_prev = Vector3::zeros();
    let mut omega_dot_prev = Vector3::zeros();
    let mut acc_prev = -gravity;
    for i in 0..n {
        let r = ws.rot[i];
        let omega_in = r.apply_t(&omega_prev);
        // ω_i = Rᵀω + q̇ z and ω̇_i = Rᵀω̇ + (Rᵀω) × q̇ z + q̈ z, with z = (0, 0, 1) written out.
        let mut omega = omega_in;
        omega.z += qd[i];
        let mut omega_dot = r.apply_t(&omega_dot_prev);
        omega_dot.x += omega_in.y * qd[i];
        omega_dot.y -= omega_in.x * qd[i];
        omega_dot.z += qdd[i];
        // Most D-H rows of an arm have no offset (p = 0): skip the lever-arm terms there.
        let acc = if ws.pos_is_zero[i] {
            r.apply_t(&acc_prev)
        } else {
            let p = ws.pos[i];
            r.apply_t(
                &(omega_dot_prev.cross(&p) + omega_prev.cross(&omega_prev.cross(&p)) + acc_prev),
            )
        };
        let link = &model.joints()[i].link;
        let c = link.com_m;
        let acc_com = omega_dot.cross(&c) + omega.cross(&omega.cross(&c)) + acc;
        ws.force[i] = acc_com * link.mass_kg;
        ws.moment[i] = link.inertia_kg_m2 * omega_dot + omega.cross(&(link.inertia_kg_m2 * omega));
        omega_prev = omega;
        omega_dot_prev = omega_dot;
        acc_prev = acc;
    }
    let mut f_next = Vector3::zeros();
    let mut n_next = Vector3::zeros();
    for i in (0..n).rev() {
        let c = model.joints()[i].link.com_m;
        let mut f = ws.force[i];
        let mut nm = ws.moment[i] + c.cross(&ws.force[i]);
        if i + 1 < n {
            // Force and moment of the outer link, expressed in this frame.
            let f_out = ws.rot[i + 1].apply(&f_next);
            f += f_out;
            nm += ws.rot[i + 1].apply(&n_next);
            if !ws.pos_is_zero[i + 1] {
                nm += ws.pos[i + 1].cross(&f_out);
            }
        }
        tau[i] = nm.z;
        f_next = f;
        n_next = nm;
    }
}

/// Inverse dynamics: τ = M(q)·q̈ + c(q, q̇) + g(q) (friction not included).
pub fn rnea(
    model: &ArmModel,
    ws: &mut Workspace,
    q: &[f64],
    qd: &[f64],
    qdd: &[f64],
    tau: &mut [f64],
) {
    check_len(ws, "qd", qd);
    check_len(ws, "qdd", qdd);
    check_len(ws, "tau", tau);
    ws.update_joint_rotations(model, q);
    rnea_with_gravity(model, ws, qd, qdd, model.gravity_m_s2(), tau);
    add_armature_torque(model, qdd, tau);
}

/// The rotors' inertia torque a_i·q̈_i (Pinocchio's armature): with [`crba`]'s diag(a) it keeps
/// τ = M(q)·q̈ + c + g exact. The rotor's gyroscopic terms are neglected, as Pinocchio and
/// MuJoCo do (they scale with 1/gear against the armature's gear²).
fn add_armature_torque(model: &ArmModel, qdd: &[f64], tau: &mut [f64]) {
    for ((t, j), a) in tau.iter_mut().zip(model.joints()).zip(qdd) {
        // Skipped without a drivetrain so that the rigid model's bits do not change.
        if let Some(d) = &j.drivetrain {
            *t += d.armature_kg_m2 * a;
        }
    }
}

/// Gravity torque g(q) = rnea(q, 0, 0).
pub fn gravity(model: &ArmModel, ws: &mut Workspace, q: &[f64], g: &mut [f64]) {
    let zero = [0.0; MAX_JOINTS];
    let n = ws.n;
    rnea(model, ws, q, &zero[..n], &zero[..n], g);
}

/// Coriolis and centrifugal torque c(q, q̇) = C(q, q̇)·q̇ (no gravity).
pub fn bias(model: &ArmModel, ws: &mut Workspace, q: &[f64], qd: &[f64], c: &mut [f64]) {
    check_len(ws, "qd", qd);
    check_len(ws, "c", c);
    let zero = [0.0; MAX_JOINTS];
    ws.update_joint_rotations(model, q);
    let n = ws.n;
    rnea_with_gravity(model, ws, qd, &zero[..n], Vector3::zeros(), c);
}

/// c(q, q̇) + g(q) in one pass (Pinocchio's `nonLinearEffects`).
pub fn nonlinear_effects(
    model: &ArmModel,
    ws: &mut Workspace,
    q: &[f64],
    qd: &[f64],
    out: &mut [f64],
) {
    let zero = [0.0; MAX_JOINTS];
    let n = ws.n;
    rnea(model, ws, q, qd, &zero[..n], out);
}

/// World rotations and origins of every joint frame and of the tool frame (index n); the joint
/// rotations in `ws` must be current.
pub(crate) fn update_world_poses(ws: &mut Workspace) {
    let mut r = Matrix3::identity();
    let mut o = Vector3::zeros();
    for i in 0..ws.n {
        o += r * ws.pos[i];
        r *= ws.rot[i].matrix();
        ws.world_rot[i] = r;
        ws.world_pos[i] = o;
    }
    ws.world_pos[ws.n] = o + r * ws.tool_pos;
    ws.world_rot[ws.n] = r * ws.tool_rot;
}

/// |d|²·E − d·dᵀ: the parallel-axis term for a unit mass at offset d.
fn parallel_axis(d: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::identity() * d.norm_squared() - d * d.transpose()
}

/// The composite-rigid-body algorithm: fills `ws.mass` with M(q) and returns it.
///
/// For each joint j, the bodies j..n move as one composite body when only q̈_j is non-zero; the
/// wrench it needs, carried inwards to joint i ≤ j, gives M_ij. Composites are kept in each
/// joint's own frame as (mass, first moment h = m·c, inertia about the frame origin), so no
/// world-frame kinematics is needed.
pub fn crba<'w>(model: &ArmModel, ws: &'w mut Workspace, q: &[f64]) -> &'w JointMatrix {
    ws.update_joint_rotations(model, q);
    crba_current(model, ws);
    &ws.mass
}

fn crba_current(model: &ArmModel, ws: &mut Workspace) {
    let n = ws.n;
    for k in (0..n).rev() {
        let link = &model.joints()[k].link;
        let (mut m, mut h, mut io) = (
            link.mass_kg,
            link.com_m * link.mass_kg,
            ws.link_inertia_origin[k],
        );
        if k + 1 < n {
            // The outer composite, moved from frame k+1 into frame k: rotate, then shift the
            // reference point from p to the origin (parallel axis with a first moment).
            let (r, p) = (ws.rot[k + 1], ws.pos[k + 1]);
            let (mc, hc) = (ws.comp_mass[k + 1], r.apply(&ws.comp_com[k + 1]));
            let mut ic = r.conjugate_symmetric(&ws.comp_inertia[k + 1]);
            if !ws.pos_is_zero[k + 1] {
                ic += parallel_axis(&p) * mc + Matrix3::identity() * (2.0 * p.dot(&hc))
                    - p * hc.transpose()
                    - hc * p.transpose();
            }
            m += mc;
            h += hc + p * mc;
            io += ic;
        }
        ws.comp_mass[k] = m;
        ws.comp_com[k] = h;
        ws.comp_inertia[k] = io;
    }
    for j in 0..n {
        // Unit q̈_j about z_j: force ż × h, moment about the origin I_o·z.
        let h = ws.comp_com[j];
        let mut f = Vector3::new(-h.y, h.x, 0.0);
        let mut nm = ws.comp_inertia[j].column(2).into_owned();
        ws.mass.set(j, j, nm.z);
        for i in (0..j).rev() {
            let (r, p) = (ws.rot[i + 1], ws.pos[i + 1]);
            f = r.apply(&f);
            nm = r.apply(&nm);
            if !ws.pos_is_zero[i + 1] {
                nm += p.cross(&f);
            }
            ws.mass.set(i, j, nm.z);
            ws.mass.set(j, i, nm.z);
        }
    }
    // M = M_rigid + diag(armature): the rotor turns at gear × q̇_j, so its kinetic energy is
    // ½·J_rotor·gear²·q̇_j², on the diagonal only (Pinocchio's and MuJoCo's armature).
    for (j, joint) in model.joints().iter().enumerate() {
        if let Some(d) = &joint.drivetrain {
            ws.mass.set(j, j, ws.mass.get(j, j) + d.armature_kg_m2);
        }
    }
}

/// M(q) (left in `ws.mass` and returned) and c(q, q̇) + g(q) in `nle`, sharing one evaluation of
/// the joint rotations (the controllers need only M v + c + g, which [`rnea`] gives in one pass).
pub fn mass_and_nonlinear_effects<'w>(
    model: &ArmModel,
    ws: &'w mut Workspace,
    q: &[f64],
    qd: &[f64],
    nle: &mut [f64],
) -> &'w JointMatrix {
    check_len(ws, "qd", qd);
    check_len(ws, "nle", nle);
    let zero = [0.0; MAX_JOINTS];
    let n = ws.n;
    ws.update_joint_rotations(model, q);
    rnea_with_gravity(model, ws, qd, &zero[..n], model.gravity_m_s2(), nle);
    crba_current(model, ws);
    &ws.mass
}

/// Friction torque of eq. (2), f = fc·sign(q̇) + fv·q̇, with the exact sign function; fc and fv
/// include a drivetrain's friction referred to the joint ([`crate::model::Joint::total_friction`]).
pub fn friction_torque(model: &ArmModel, qd: &[f64], f: &mut [f64]) {
    for ((out, j), v) in f.iter_mut().zip(model.joints()).zip(qd) {
        *out = j.total_friction().torque_nm(*v);
    }
}

/// Forward dynamics: q̈ = M(q)⁻¹ (τ − c(q, q̇) − g(q)), by CRBA and Cholesky. `tau` is the net
/// joint torque (subtract friction before calling, as the simulator does). Leaves M(q) in
/// `ws.mass`.
pub fn forward_dynamics(
    model: &ArmModel,
    ws: &mut Workspace,
    q: &[f64],
    qd: &[f64],
    tau: &[f64],
    qdd: &mut [f64],
) -> Result<(), NotPositiveDefinite> {
    check_len(ws, "tau", tau);
    check_len(ws, "qdd", qdd);
    let n = ws.n;
    let zero = [0.0; MAX_JOINTS];
    let mut nle = [0.0; MAX_JOINTS];
    ws.update_joint_rotations(model, q);
    rnea_with_gravity(
        model,
        ws,
        qd,
        &zero[..n],
        model.gravity_m_s2(),
        &mut nle[..n],
    );
    crba_current(model, ws);
    ws.chol = ws.mass;
    ws.chol.cholesky_in_place()?;
    for i in 0..n {
        ws.tmp[i] = tau[i] - nle[i];
    }
    ws.chol.cholesky_solve_in_place(&mut ws.tmp[..n]);
    qdd.copy_from_slice(&ws.tmp[..n]);
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_single_pendulum_matches_its_closed_form() {
        // One link swinging about a horizontal axis: z1 is horizontal when α0 = 90°.
        use crate::model::{Friction, Joint, JointLimits, LinkInertia};
        let (m, l, izz) = (2.0, 0.3, 0.01);
        let joint = Joint {
            name: "p".into(),
            dh: DhRow {
                alpha_rad: std::f64::consts::FRAC_PI_2,
                a_m: 0.0,
                d_m: 0.0,
                theta_offset_rad: 0.0,
            },
            link: LinkInertia {
                mass_kg: m,
                com_m: Vector3::new(l, 0.0, 0.0),
                inertia_kg_m2: Matrix3::from_diagonal(&Vector3::new(0.004, 0.008, izz)),
            },
            friction: Friction::default(),
            limits: JointLimits::default(),
            drivetrain: None,
        };
        let arm = ArmModel::new(
            "pendulum",
            vec![joint],
            Vector3::new(0.0, 0.0, -9.81),
            DhRow {
                alpha_rad: 0.0,
                a_m: 0.0,
                d_m: 0.0,
                theta_offset_rad: 0.0,
            },
        )
        .unwrap();
        let mut ws = Workspace::new(&arm);
        let q = 0.7;
        let (qd, qdd) = (1.3, -0.4);
        let mut tau = [0.0];
        rnea(&arm, &mut ws, &[q], &[qd], &[qdd], &mut tau);
        // Frame 1's x axis at q is (cos q, 0, sin q) in the base, so the COM height is l·sin q.
        let inertia = izz + m * l * l;
        let expected = inertia * qdd + m * 9.81 * l * q.cos();
        assert!(
            (tau[0] - expected).abs() < 1e-12,
            "{} vs {expected}",
            tau[0]
        );
        let mm = crba(&arm, &mut ws, &[q]);
        assert!((mm.get(0, 0) - inertia).abs() < 1e-14);
    }
}

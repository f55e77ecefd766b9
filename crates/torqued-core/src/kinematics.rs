//! Forward kinematics of every frame, the terminal (tool) point, and its Jacobian.
//!
//! ```
//! use torqued_core::{dynamics::Workspace, kinematics, model::ArmModel};
//! let arm = ArmModel::paper_arm();
//! let mut ws = Workspace::new(&arm);
//! let tip = kinematics::terminal_point(&arm, &mut ws, &[0.0; 4]);
//! assert!((tip - nalgebra::Vector3::new(0.754, 0.0, 0.0)).norm() < 1e-12);
//! ```

use nalgebra::{Matrix3, Vector3};

use crate::dynamics::{update_world_poses, Workspace};
use crate::model::{ArmModel, MAX_JOINTS};

/// A frame's pose in the base frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pose {
    pub rotation: Matrix3<f64>,
    pub origin_m: Vector3<f64>,
}

/// Computes the pose of every joint frame (1..n) and of the tool frame. Afterwards
/// [`frame_pose`] reads them.
pub fn forward_kinematics(model: &ArmModel, ws: &mut Workspace, q: &[f64]) {
    ws.update_joint_rotations(model, q);
    update_world_poses(ws);
}

/// The pose of frame `i` (0-based joint index; `model.dof()` is the tool frame) as left by the
/// last [`forward_kinematics`] call.
pub fn frame_pose(ws: &Workspace, i: usize) -> Pose {
    Pose {
        rotation: ws.world_rot[i],
        origin_m: ws.world_pos[i],
    }
}

/// The terminal point in the base frame.
pub fn terminal_point(model: &ArmModel, ws: &mut Workspace, q: &[f64]) -> Vector3<f64> {
    forward_kinematics(model, ws, q);
    ws.world_pos[ws.n]
}

/// The terminal point's positional Jacobian (∂p/∂q, 3 × n, column j in `jac[..][j]`), and returns
/// the terminal point. Column j is z_j × (p − o_j) for a revolute joint.
pub fn terminal_jacobian(
    model: &ArmModel,
    ws: &mut Workspace,
    q: &[f64],
    jac: &mut [[f64; MAX_JOINTS]; 3],
) -> Vector3<f64> {
    let p = terminal_point(model, ws, q);
    for j in 0..ws.n {
        let z = ws.world_rot[j].column(2).into_owned();
        let col = z.cross(&(p - ws.world_pos[j]));
        for (row, v) in jac.iter_mut().zip(col.iter()) {
            row[j] = *v;
        }
    }
    p
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn jacobian_matches_finite_differences() {
        let arm = ArmModel::paper_arm();
        let mut ws = Workspace::new(&arm);
        let q = [0.3, -0.5, 0.9, 1.2];
        let mut jac = [[0.0; MAX_JOINTS]; 3];
        terminal_jacobian(&arm, &mut ws, &q, &mut jac);
        let h = 1e-6;
        for j in 0..4 {
            let (mut qp, mut qm) = (q, q);
            qp[j] += h;
            qm[j] -= h;
            let d = (terminal_point(&arm, &mut ws, &qp) - terminal_point(&arm, &mut ws, &qm))
                / (2.0 * h);
            for r in 0..3 {
                assert!((jac[r][j] - d[r]).abs() < 1e-8, "J[{r}][{j}]");
            }
        }
    }

    #[test]
    fn joint_four_moves_the_terminal_point() {
        // paper-notes item 8: with the literal α4 = 0 the tip would sit on joint 4's axis.
        let arm = ArmModel::paper_arm();
        let mut ws = Workspace::new(&arm);
        let a = terminal_point(&arm, &mut ws, &[0.0, 0.0, 0.0, 0.0]);
        let b = terminal_point(&arm, &mut ws, &[0.0, 0.0, 0.0, 0.5]);
        assert!((a - b).norm() > 0.1);
    }
}

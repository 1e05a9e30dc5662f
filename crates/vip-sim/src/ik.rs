//! Damped-least-squares inverse kinematics for the tool centre point, on a scratch copy of
//! the simulation data so the running episode is never disturbed.
//!
//! One iteration: `dq = Jᵀ (J Jᵀ + λ² I)⁻¹ e + (I − J⁺J) k (q_home − q)`, where `e` stacks
//! the position error and the orientation error (rotation vector) in world coordinates and
//! the null-space term keeps the elbow near the home posture.

use std::sync::Arc;

use mujoco_rs::prelude::*;
use nalgebra::{Matrix6, SMatrix, SVector, UnitQuaternion, Vector3, Vector6};

use crate::robot::{ARM_DOF, HOME_QPOS, JOINT_LIMITS};

type Jacobian = SMatrix<f64, 6, ARM_DOF>;

/// Settings of the IK solver.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct IkConfig {
    /// Damping λ of the least-squares solve.
    pub damping: f64,
    /// Maximum iterations per solve.
    pub max_iterations: usize,
    /// Stop once the weighted error norm is below this.
    pub tolerance: f64,
    /// Weight of the orientation error (rad) against the position error (m).
    pub rotation_weight: f64,
    /// Gain of the null-space pull towards the home posture.
    pub posture_gain: f64,
    /// Largest joint change per iteration (rad).
    pub max_step: f64,
}

impl Default for IkConfig {
    fn default() -> Self {
        Self {
            damping: 0.02,
            max_iterations: 12,
            tolerance: 1e-4,
            rotation_weight: 0.3,
            posture_gain: 0.05,
            max_step: 0.2,
        }
    }
}

/// Solves joint targets for a TCP pose.
pub struct IkSolver {
    data: MjData<Arc<MjModel>>,
    site: usize,
    qpos_adr: [usize; ARM_DOF],
    dof_adr: [usize; ARM_DOF],
    config: IkConfig,
}

impl IkSolver {
    /// A solver for `model`'s arm joints `joint1..joint7` and the site `tcp`.
    pub fn new(
        model: Arc<MjModel>,
        site: usize,
        qpos_adr: [usize; ARM_DOF],
        dof_adr: [usize; ARM_DOF],
    ) -> Self {
        let data = MjData::new(model);
        Self { data, site, qpos_adr, dof_adr, config: IkConfig::default() }
    }

    /// Forward kinematics: TCP position and orientation for joint positions `q`.
    pub fn tcp_pose(&mut self, q: &[f64; ARM_DOF]) -> (Vector3<f64>, UnitQuaternion<f64>) {
        self.set_q(q);
        self.data.kinematics();
        self.current_pose()
    }

    /// Joint positions, starting from `q_start`, that put the TCP at `pos` with orientation
    /// `quat` (w, x, y, z); limits are respected. Returns the joints and the final error norm.
    pub fn solve(
        &mut self,
        q_start: &[f64; ARM_DOF],
        pos: [f64; 3],
        quat: [f64; 4],
    ) -> ([f64; ARM_DOF], f64) {
        let target_p = Vector3::from(pos);
        let target_q = UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(
            quat[0], quat[1], quat[2], quat[3],
        ));
        let cfg = self.config;
        let mut q = SVector::<f64, ARM_DOF>::from_column_slice(q_start);
        let home = SVector::<f64, ARM_DOF>::from_column_slice(&HOME_QPOS);
        let mut err_norm = f64::INFINITY;
        for _ in 0..cfg.max_iterations {
            self.set_q(&q.into());
            self.data.kinematics();
            self.data.com_pos();
            let (p, r) = self.current_pose();
            let e_pos = target_p - p;
            let e_rot = rotation_error(&target_q, &r) * cfg.rotation_weight;
            let e = Vector6::new(e_pos.x, e_pos.y, e_pos.z, e_rot.x, e_rot.y, e_rot.z);
            err_norm = e.norm();
            if err_norm < cfg.tolerance {
                break;
            }
            let mut jac = self.jacobian();
            for r in 3..6 {
                for c in 0..ARM_DOF {
                    jac[(r, c)] *= cfg.rotation_weight;
                }
            }
            let jjt = jac * jac.transpose() + Matrix6::identity() * cfg.damping * cfg.damping;
            let Some(inv) = jjt.try_inverse() else { break };
            let pinv = jac.transpose() * inv;
            let null = SMatrix::<f64, ARM_DOF, ARM_DOF>::identity() - pinv * jac;
            let mut dq = pinv * e + null * ((home - q) * cfg.posture_gain);
            let m = dq.amax();
            if m > cfg.max_step {
                dq *= cfg.max_step / m;
            }
            q += dq;
            for (i, (lo, hi)) in JOINT_LIMITS.iter().enumerate() {
                q[i] = q[i].clamp(*lo, *hi);
            }
        }
        (q.into(), err_norm)
    }

    fn set_q(&mut self, q: &[f64; ARM_DOF]) {
        let qpos = self.data.qpos_mut();
        for (i, adr) in self.qpos_adr.iter().enumerate() {
            qpos[*adr] = q[i];
        }
    }

    fn current_pose(&self) -> (Vector3<f64>, UnitQuaternion<f64>) {
        let p = self.data.site_xpos()[self.site];
        let m = self.data.site_xmat()[self.site];
        (Vector3::from(p), quat_from_xmat(&m))
    }

    fn jacobian(&self) -> Jacobian {
        let (jacp, jacr) = self.data.jac_site(true, true, self.site);
        let nv = jacp.len() / 3;
        let mut j = Jacobian::zeros();
        for (c, dof) in self.dof_adr.iter().enumerate() {
            for r in 0..3 {
                j[(r, c)] = jacp[r * nv + dof];
                j[(r + 3, c)] = jacr[r * nv + dof];
            }
        }
        j
    }
}

/// Orientation from MuJoCo's row-major 3x3 `xmat`.
pub fn quat_from_xmat(m: &[f64; 9]) -> UnitQuaternion<f64> {
    let rot = nalgebra::Matrix3::new(m[0], m[1], m[2], m[3], m[4], m[5], m[6], m[7], m[8]);
    UnitQuaternion::from_rotation_matrix(&nalgebra::Rotation3::from_matrix_unchecked(rot))
}

/// Rotation vector (world frame) that turns `current` into `target`.
pub fn rotation_error(target: &UnitQuaternion<f64>, current: &UnitQuaternion<f64>) -> Vector3<f64> {
    let d = target * current.inverse();
    d.scaled_axis()
}

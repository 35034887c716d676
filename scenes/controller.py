"""Cartesian control: an end-effector pose target -> joint targets for the arm's servos.

Inverse kinematics is damped least squares on `mj_jacSite`, solved on a private `MjData` so
the simulation state is never touched. Between two 10 Hz targets the servo set-points move
linearly, with a velocity feed-forward term so the servos do not trail the moving set-point.
"""

from __future__ import annotations

import mujoco
import numpy as np

from scenes.world import ARM_JOINTS


class CartesianController:
    """Damped-least-squares IK for one site of the arm.

    Args:
        model: the compiled task model.
        site: name of the tool-centre-point site.
        damping: lambda of the damped pseudo-inverse (m); keeps steps bounded near
            singularities.
        iterations: Gauss-Newton steps per solve; warm-started from the last solution, so a
            few are enough at 10 Hz.
    """

    def __init__(
        self, model: mujoco.MjModel, site: str, damping: float = 0.02, iterations: int = 12
    ) -> None:
        self.model = model
        self.site_id = model.site(site).id
        self.qpos_adr = np.array([model.jnt_qposadr[model.joint(j).id] for j in ARM_JOINTS])
        self.dof_adr = np.array([model.jnt_dofadr[model.joint(j).id] for j in ARM_JOINTS])
        self.joint_range = np.array([model.jnt_range[model.joint(j).id] for j in ARM_JOINTS])
        self.damping = damping
        self.iterations = iterations
        self._data = mujoco.MjData(model)
        self._jacp = np.zeros((3, model.nv))
        self._jacr = np.zeros((3, model.nv))
        # Servo derivative gain over stiffness (s): feed-forward that cancels the lag.
        act = [model.actuator(j.replace("_joint", "")).id for j in ARM_JOINTS]
        self.lag_time = -model.actuator_biasprm[act, 2] / model.actuator_gainprm[act, 0]

    def site_pose(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Forward kinematics: (6,) joint angles -> site position (3,), quaternion (4,)."""
        data = self._data
        data.qpos[self.qpos_adr] = q
        mujoco.mj_kinematics(self.model, data)
        quat = np.zeros(4)
        mujoco.mju_mat2Quat(quat, data.site_xmat[self.site_id])
        return data.site_xpos[self.site_id].copy(), quat

    def solve(self, pos: np.ndarray, quat: np.ndarray, q_init: np.ndarray) -> np.ndarray:
        """Joint angles (6,) that put the site at pos (3,) with orientation quat (4,)."""
        model, data = self.model, self._data
        q = np.array(q_init, dtype=np.float64)
        err = np.zeros(6)
        site_quat = np.zeros(4)
        local = np.zeros(3)
        lam2 = self.damping**2
        for _ in range(self.iterations):
            data.qpos[self.qpos_adr] = q
            mujoco.mj_kinematics(self.model, data)
            mujoco.mj_comPos(model, data)
            err[:3] = pos - data.site_xpos[self.site_id]
            mujoco.mju_mat2Quat(site_quat, data.site_xmat[self.site_id])
            # mju_subQuat gives the rotation in the site's own frame; the Jacobian is in
            # world coordinates.
            mujoco.mju_subQuat(local, quat, site_quat)
            err[3:] = data.site_xmat[self.site_id].reshape(3, 3) @ local
            if np.linalg.norm(err[:3]) < 1e-5 and np.linalg.norm(err[3:]) < 1e-4:
                break
            mujoco.mj_jacSite(model, data, self._jacp, self._jacr, self.site_id)
            jac = np.vstack([self._jacp[:, self.dof_adr], self._jacr[:, self.dof_adr]])
            dq = jac.T @ np.linalg.solve(jac @ jac.T + lam2 * np.eye(6), err)
            # Bounded steps keep the iteration on one branch of the solution.
            scale = max(1.0, np.abs(dq).max() / 0.5)
            q = np.clip(q + dq / scale, self.joint_range[:, 0], self.joint_range[:, 1])
        return q

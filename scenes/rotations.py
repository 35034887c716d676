"""Roll-pitch-yaw angles of the action and the end-effector pose.

Convention: R = Rz(yaw) @ Ry(pitch) @ Rx(roll), fixed (extrinsic) x-y-z axes, which MuJoCo
calls the euler sequence "XYZ". The tool-centre-point frames are chosen so that the working
pose of each tool (pointing straight down) is roll = pitch = yaw = 0, far from the +-pi wrap.
"""

from __future__ import annotations

import mujoco
import numpy as np


def rpy_to_quat(rpy: np.ndarray) -> np.ndarray:
    """(3,) roll, pitch, yaw in radians -> (4,) unit quaternion w, x, y, z."""
    quat = np.zeros(4)
    mujoco.mju_euler2Quat(quat, np.asarray(rpy, dtype=np.float64), "XYZ")
    return quat


def mat_to_rpy(mat: np.ndarray) -> np.ndarray:
    """(3, 3) or (9,) rotation matrix -> (3,) roll, pitch, yaw (inverse of `rpy_to_quat`)."""
    r = np.asarray(mat, dtype=np.float64).reshape(3, 3)
    roll = np.arctan2(r[2, 1], r[2, 2])
    pitch = np.arcsin(np.clip(-r[2, 0], -1.0, 1.0))
    yaw = np.arctan2(r[1, 0], r[0, 0])
    return np.array([roll, pitch, yaw])


def quat_to_rpy(quat: np.ndarray) -> np.ndarray:
    """(4,) quaternion w, x, y, z -> (3,) roll, pitch, yaw."""
    mat = np.zeros(9)
    mujoco.mju_quat2Mat(mat, np.asarray(quat, dtype=np.float64))
    return mat_to_rpy(mat)


def wrap_angle(angle: np.ndarray | float) -> np.ndarray:
    """Angles wrapped into [-pi, pi)."""
    return (np.asarray(angle) + np.pi) % (2 * np.pi) - np.pi

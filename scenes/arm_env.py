"""What the duck and drum environments share: a gymnasium.Env around one UR5e task world.

The action is an absolute tool-centre-point pose target in the world frame,
[x, y, z, roll, pitch, yaw, gripper] (metres, radians; the gripper value is kept for the
paper's action layout and ignored by these tools). Each `step` turns it into joint targets by
inverse kinematics and runs `substeps` physics steps (10 Hz control over 500 Hz physics).
"""

from __future__ import annotations

import numbers
from typing import Any

import gymnasium
import mujoco
import numpy as np
from gymnasium import spaces

from scenes.camera import Camera
from scenes.config import TaskConfig, task_config
from scenes.controller import CartesianController
from scenes.errors import ActionError, SceneError
from scenes.rotations import mat_to_rpy, rpy_to_quat, wrap_angle
from scenes.world import (
    ARM_JOINTS,
    CAMERA_NAME,
    HOME_QPOS,
    OCCLUDER_PARK,
    TCP_SITE,
    occluder_pose,
)

# Roll and pitch of the tool are limited to this tilt from pointing straight down (rad).
MAX_TILT = 0.6


class ArmTaskEnv(gymnasium.Env):
    """Base class; subclasses build the world and define reset, rewards and success.

    Args:
        image_size: side of the square camera image (96 by default; 224 as in the paper).
        camera: False skips rendering (the image is then all zeros), for speed tests.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}
    task = ""
    # Reachable box of TCP positions, (2, 3) low/high in metres; targets are clipped to it.
    workspace = np.array([[0.2, -0.4, 0.0], [0.8, 0.4, 0.6]])
    # ... intersected with a ball the arm can reach with the tool pointing down: centred
    # below the shoulder by the tool's length, radius measured by IK (a little margin kept).
    reach_centre = np.array([0.0, 0.0, -0.14])
    reach_radius = 0.82
    # Nominal start of the TCP and how far each episode's start is randomised from it.
    start_pos = np.array([0.36, 0.0, 0.40])
    start_jitter = np.array([0.04, 0.08, 0.04])

    def __init__(
        self, image_size: int = 96, camera: bool = True, render_mode: str | None = None
    ) -> None:
        if (
            isinstance(image_size, bool)
            or not isinstance(image_size, numbers.Integral)
            or not 16 <= image_size <= 480
        ):
            raise SceneError(f"image_size must be an integer in 16..480, got {image_size!r}.")
        if render_mode not in (None, "rgb_array"):
            raise SceneError(f"render_mode must be None or 'rgb_array', got {render_mode!r}.")
        self.render_mode = render_mode
        self.config: TaskConfig = task_config(self.task)
        self.control_dt = self.config.control_dt
        self.image_size = int(image_size)
        self.model = self._build_spec().compile()
        self.data = mujoco.MjData(self.model)
        self.physics_dt = self.model.opt.timestep
        self.substeps = self.config.substeps
        self.tcp_id = self.model.site(TCP_SITE).id
        self.controller = CartesianController(self.model, TCP_SITE)
        self.qpos_adr = self.controller.qpos_adr
        self.dof_adr = self.controller.dof_adr
        self.act_ids = np.array(
            [self.model.actuator(j.replace("_joint", "")).id for j in ARM_JOINTS]
        )
        self.occluder_mocap = self.model.body_mocapid[self.model.body("occluder").id]
        self.occluded = False
        self._camera = Camera(self.model, CAMERA_NAME, self.image_size) if camera else None
        # A closed-loop policy reads the camera only when it replans (every h steps); setting
        # this False for the steps in between skips rendering them, and the observation then
        # carries the last rendered frame. Rendering is most of the cost of a step.
        self.render_every_step = True
        self._last_image: np.ndarray | None = None

        low = np.concatenate([self.workspace[0], [-MAX_TILT, -MAX_TILT, -np.pi, 0.0]])
        high = np.concatenate([self.workspace[1], [MAX_TILT, MAX_TILT, np.pi, 1.0]])
        self.action_space = spaces.Box(low=low, high=high, dtype=np.float64)
        self.observation_space = spaces.Dict(
            {
                "image": spaces.Box(0, 255, (self.image_size, self.image_size, 3), np.uint8),
                "ee_pose": spaces.Box(-np.inf, np.inf, (7,), np.float64),
            }
        )
        self.instruction = self.config.instructions[0]
        self.episode_id = 0
        self.episode_seed = 0
        self.steps = 0
        self._episode_over = False  # stepping on after the end is an error, not more physics
        self._q_cmd = HOME_QPOS.copy()
        self._last_target = np.zeros(7)

    # ----------------------------------------------------------------- subclass hooks
    def _build_spec(self) -> mujoco.MjSpec:
        raise NotImplementedError

    def _reset_task(self, rng: np.random.Generator) -> None:
        """Randomise the task objects (after the arm is placed)."""

    def _physics_substep(self, index: int) -> None:
        """Called before each physics step of a control step (water forces, ...)."""

    def _after_physics_step(self) -> None:
        """Called after each physics step (drum sensor, ...)."""

    def _evaluate(self) -> tuple[float, bool, str, dict[str, Any]]:
        """After a control step: reward, terminated, failure reason, task info."""
        raise NotImplementedError

    def _target_pos(self) -> np.ndarray:
        raise NotImplementedError

    def _instruction_choices(self) -> tuple[str, ...]:
        """The paraphrases this episode's instruction is drawn from (at reset)."""
        return self.config.instructions

    # ----------------------------------------------------------------- gymnasium API
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        super().reset(seed=seed)
        rng = self.np_random
        model, data = self.model, self.data
        mujoco.mj_resetData(model, data)
        start = self.start_pos + rng.uniform(-1.0, 1.0, 3) * self.start_jitter
        start_rpy = np.array([0.0, 0.0, rng.uniform(-0.2, 0.2)])
        q = self.controller.solve(start, rpy_to_quat(start_rpy), HOME_QPOS)
        data.qpos[self.qpos_adr] = q
        data.ctrl[self.act_ids] = q
        self._q_cmd = q.copy()
        self._reset_task(rng)
        choices = self._instruction_choices()
        self.instruction = choices[int(rng.integers(len(choices)))]
        given = (options or {}).get("instruction")
        if given is not None:  # drawn all the same, so the seed draws the same scene
            self.instruction = str(given)
        # The scripted expert draws its own per-episode variation from this seed.
        self.episode_seed = int(rng.integers(2**31))
        self.episode_id += 1
        self.steps = 0
        self._episode_over = False
        self._apply_occluder()
        mujoco.mj_forward(model, data)
        self._last_image = None  # a new episode always starts from a fresh frame
        self._last_target = self.ee_pose()
        _, _, _, task_info = self._evaluate()
        return self._observation(), self._info(task_info, failure="")

    def step(
        self, action: np.ndarray
    ) -> tuple[dict[str, np.ndarray], float, bool, bool, dict[str, Any]]:
        if self._episode_over:
            raise SceneError(
                f"The episode ended at step {self.steps} (terminated or truncated); "
                "call reset() before stepping again."
            )
        target = self.check_action(action)
        target = self.clip_action(target)
        q_goal = self.controller.solve(target[:3], rpy_to_quat(target[3:6]), self._q_cmd)
        q_start = self._q_cmd
        velocity = (q_goal - q_start) / self.control_dt
        feed_forward = self.controller.lag_time * velocity
        data = self.data
        for i in range(self.substeps):
            alpha = (i + 1) / self.substeps
            data.ctrl[self.act_ids] = q_start + alpha * (q_goal - q_start) + feed_forward
            self._physics_substep(i)
            mujoco.mj_step(self.model, data)
            self._after_physics_step()
        data.ctrl[self.act_ids] = q_goal
        self._q_cmd = q_goal
        self._last_target = target
        self.steps += 1
        reward, terminated, failure, task_info = self._evaluate()
        truncated = False
        if not terminated and self.steps >= self.config.max_episode_steps:
            truncated = True
            failure = "time limit"
        self._episode_over = bool(terminated or truncated)
        return (
            self._observation(),
            reward,
            terminated,
            truncated,
            self._info(task_info, failure=failure),
        )

    def render(self) -> np.ndarray | None:
        if self.render_mode != "rgb_array":
            return None
        return self._image()

    def close(self) -> None:
        if self._camera is not None:
            self._camera.close()

    # ----------------------------------------------------------------- helpers
    def check_action(self, action: Any) -> np.ndarray:
        """The action as a (7,) float64 array; raises ActionError and changes nothing."""
        if np.iscomplexobj(action):
            # float64 conversion would silently drop the imaginary part.
            raise ActionError(f"The action must be real numbers, got complex values {action!r}.")
        try:
            arr = np.asarray(action, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise ActionError(f"The action must be 7 numbers, got {action!r}.") from exc
        if arr.shape != (7,):
            raise ActionError(
                f"The action must have shape (7,) [x, y, z, roll, pitch, yaw, gripper], "
                f"got shape {arr.shape}."
            )
        if not np.all(np.isfinite(arr)):
            raise ActionError(f"The action contains NaN or infinite values: {arr.tolist()}.")
        return arr

    def clip_action(self, action: np.ndarray) -> np.ndarray:
        """A finite (7,) action moved into the reachable workspace and the tilt limits."""
        out = action.copy()
        out[:3] = np.clip(out[:3], self.workspace[0], self.workspace[1])
        offset = out[:3] - self.reach_centre
        dist = np.linalg.norm(offset)
        if dist > self.reach_radius:
            out[:3] = self.reach_centre + offset * (self.reach_radius / dist)
        out[3:5] = np.clip(wrap_angle(out[3:5]), -MAX_TILT, MAX_TILT)
        out[5] = wrap_angle(out[5])
        out[6] = np.clip(out[6], 0.0, 1.0)
        return out

    def ee_pose(self) -> np.ndarray:
        """(7,) [x, y, z, roll, pitch, yaw, gripper] of the tool-centre point."""
        pose = np.zeros(7)
        pose[:3] = self.data.site_xpos[self.tcp_id]
        pose[3:6] = mat_to_rpy(self.data.site_xmat[self.tcp_id])
        return pose

    def tcp_velocity(self) -> np.ndarray:
        """(3,) linear velocity of the tool-centre point in the world frame (m/s)."""
        vel = np.zeros(6)
        mujoco.mj_objectVelocity(
            self.model, self.data, mujoco.mjtObj.mjOBJ_SITE, self.tcp_id, vel, 0
        )
        return vel[3:]

    def observe(self) -> dict[str, np.ndarray]:
        """The observation now, with a freshly rendered frame (after a perturbation: the
        occluder moved, the duck moved), without stepping."""
        self._last_image = None
        return self._observation()

    def set_occluded(self, occluded: bool) -> None:
        """Put the occluder board in front of the camera (True) or park it (False)."""
        self.occluded = bool(occluded)
        self._apply_occluder()
        mujoco.mj_kinematics(self.model, self.data)

    def _apply_occluder(self) -> None:
        if self.occluded:
            pos, quat = occluder_pose(self.model)
        else:
            pos, quat = OCCLUDER_PARK, np.array([1.0, 0.0, 0.0, 0.0])
        self.data.mocap_pos[self.occluder_mocap] = pos
        self.data.mocap_quat[self.occluder_mocap] = quat

    def _image(self) -> np.ndarray:
        if self._camera is None:
            return np.zeros((self.image_size, self.image_size, 3), np.uint8)
        if self.render_every_step or self._last_image is None:
            self._last_image = self._camera.render(self.data)
            return self._last_image
        # A kept frame is handed out as a copy: each observation owns its array (the
        # gymnasium env checker flags observations that share one).
        return self._last_image.copy()

    def _observation(self) -> dict[str, np.ndarray]:
        return {"image": self._image(), "ee_pose": self.ee_pose()}

    def _info(self, task_info: dict[str, Any], failure: str) -> dict[str, Any]:
        info = {
            "success": False,
            "sim_time": float(self.data.time),
            "target_pos": self._target_pos(),
            "ee_pos": self.data.site_xpos[self.tcp_id].copy(),
            "failure": failure,
        }
        info.update(task_info)
        return info

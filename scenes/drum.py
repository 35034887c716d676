"""Drum Beats: strike the drum exactly N times with a drumstick, then rest.

A drum on the table carries a touch sensor over its head. `HitCounter` turns the head force,
read every physics step, into strikes. Success: exactly `target_hits` hits (1-5, three by
default: the paper's task), then the stick stays off the head and the arm rests for
`REST_TIME`; one hit more ends the episode as a failure. The count is the env's
(`scenes.make("drum", target_hits=N)`) or one episode's (`reset(options={"target_hits": N})`),
and the episode's instruction is drawn from that count's paraphrases
(`scenes/drum_instructions.py`).
"""

from __future__ import annotations

from typing import Any

import mujoco
import numpy as np

from scenes.arm_env import ArmTaskEnv
from scenes.drum_counter import HitCounter
from scenes.drum_instructions import (
    DEFAULT_COUNT,
    HELD_OUT_INSTRUCTIONS,
    TRAINING_INSTRUCTIONS,
    CountError,
    check_count,
    parse_hit_count,
)
from scenes.errors import SceneError
from scenes.tools import drumstick
from scenes.world import CameraPose, build_world

DRUM_RADIUS = 0.13
DRUM_HEIGHT = 0.14  # height of the head's top surface above the table (m)
# Drum centre is drawn uniformly from this box each episode (x, y in metres).
DRUM_REGION = np.array([[0.46, -0.10], [0.58, 0.10]])
TARGET_HITS = DEFAULT_COUNT  # hits asked for when neither the env nor the reset names a count
#: The instruction sets an episode's instruction is drawn from: the ones the demonstrations
#: were recorded with, or the phrasings no demonstration uses (`DrumEnv(phrasings=...)`).
PHRASINGS = {"training": TRAINING_INSTRUCTIONS, "held_out": HELD_OUT_INSTRUCTIONS}
REST_TIME = 2.5  # s without touching the head, arm still, after the last hit
REST_SPEED = 0.02  # m/s: the TCP counts as resting below this speed
CAMERA = CameraPose(pos=(0.98, -0.62, 0.52), lookat=(0.52, 0.0, 0.2))


def build_drum_spec() -> mujoco.MjSpec:
    spec = build_world(drumstick, CAMERA)
    drum = spec.worldbody.add_body(name="drum", mocap=True, pos=[0.52, 0.0, 0.0])
    half = (DRUM_HEIGHT - 0.008) / 2
    drum.add_geom(
        name="drum_shell",
        type=mujoco.mjtGeom.mjGEOM_CYLINDER,
        size=[DRUM_RADIUS, half, 0],
        pos=[0, 0, half],
        rgba=[0.7, 0.12, 0.1, 1.0],
    )
    # A springy, lightly damped head makes the stick bounce, as a real one does.
    drum.add_geom(
        name="drum_head",
        type=mujoco.mjtGeom.mjGEOM_CYLINDER,
        size=[DRUM_RADIUS + 0.005, 0.004, 0],
        pos=[0, 0, DRUM_HEIGHT - 0.004],
        rgba=[0.93, 0.9, 0.82, 1.0],
        solref=[0.004, 0.25],
        priority=1,
    )
    for i in range(6):
        angle = 2 * np.pi * i / 6
        drum.add_geom(
            name=f"drum_lug{i}",
            type=mujoco.mjtGeom.mjGEOM_BOX,
            size=[0.006, 0.006, 0.03],
            pos=[
                (DRUM_RADIUS + 0.004) * np.cos(angle),
                (DRUM_RADIUS + 0.004) * np.sin(angle),
                DRUM_HEIGHT * 0.55,
            ],
            rgba=[0.8, 0.8, 0.82, 1.0],
            contype=0,
            conaffinity=0,
        )
    drum.add_site(
        name="drum_head_zone",
        type=mujoco.mjtGeom.mjGEOM_CYLINDER,
        size=[DRUM_RADIUS + 0.01, 0.015, 0],
        pos=[0, 0, DRUM_HEIGHT],
        group=4,
    )
    spec.add_sensor(
        name="drum_touch",
        type=mujoco.mjtSensor.mjSENS_TOUCH,
        objtype=mujoco.mjtObj.mjOBJ_SITE,
        objname="drum_head_zone",
    )
    return spec


_ORDINALS = ("first", "second", "third", "fourth", "fifth", "sixth")


class DrumEnv(ArmTaskEnv):
    """Drum Beats. info: `hits` (int), `target_hits` (int), `head_force` (N), `success`,
    `failure`, ...

    Args:
        target_hits: strikes asked for in every episode (1-5; default 3), unless a reset's
            `options={"target_hits": N}` asks for another count in that episode.
        phrasings: "training" (default) or "held_out": which paraphrases of the count an
            episode's instruction is drawn from.

    Reward: 1 on the step that succeeds, 0 otherwise.
    """

    task = "drum"
    workspace = np.array([[0.25, -0.35, 0.05], [0.75, 0.35, 0.55]])
    reach_centre = np.array([0.0, 0.0, 0.163 - 0.30])  # shoulder height - stick length
    reach_radius = 0.82

    def __init__(
        self,
        image_size: int = 96,
        camera: bool = True,
        render_mode: str | None = None,
        target_hits: int = TARGET_HITS,
        phrasings: str = "training",
    ) -> None:
        if phrasings not in PHRASINGS:
            raise SceneError(
                f"Unknown phrasings {phrasings!r}; expected one of {', '.join(PHRASINGS)}."
            )
        self.phrasings = PHRASINGS[phrasings]
        self.default_target_hits = check_count(target_hits)
        self.target_hits = self.default_target_hits
        super().__init__(image_size=image_size, camera=camera, render_mode=render_mode)
        self.instruction = TRAINING_INSTRUCTIONS[self.target_hits][0]
        self.counter = HitCounter()
        self.drum_mocap = self.model.body_mocapid[self.model.body("drum").id]
        self.touch_adr = self.model.sensor_adr[self.model.sensor("drum_touch").id]
        self.head_force = 0.0

    def _build_spec(self) -> mujoco.MjSpec:
        return build_drum_spec()

    @property
    def drum_pos(self) -> np.ndarray:
        """(3,) centre of the drum head's top surface."""
        return self.data.mocap_pos[self.drum_mocap] + np.array([0.0, 0.0, DRUM_HEIGHT])

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """As gymnasium's; `options={"target_hits": N}` asks for N strikes in this episode
        (the env's count otherwise), `options={"instruction": text}` gives the episode that
        text and the count it names (`parse_hit_count`; both given must agree). The count does
        not change the scene a seed draws."""
        options = options or {}
        count = options.get("target_hits")
        count = None if count is None else check_count(count)
        if options.get("instruction") is not None:
            said = parse_hit_count(str(options["instruction"]))
            if count is not None and said != count:
                raise CountError(
                    f"target_hits={count} and the instruction {options['instruction']!r} "
                    f"({said} strikes) disagree."
                )
            count = said
        self.target_hits = self.default_target_hits if count is None else count
        return super().reset(seed=seed, options=options)

    def _instruction_choices(self) -> tuple[str, ...]:
        return self.phrasings[self.target_hits]

    def _reset_task(self, rng: np.random.Generator) -> None:
        xy = rng.uniform(DRUM_REGION[0], DRUM_REGION[1])
        self.data.mocap_pos[self.drum_mocap] = [xy[0], xy[1], 0.0]
        self.counter.reset()
        self.head_force = 0.0

    def _after_physics_step(self) -> None:
        self.head_force = float(self.data.sensordata[self.touch_adr])
        self.counter.update(self.head_force, self.physics_dt)

    def _target_pos(self) -> np.ndarray:
        return self.drum_pos

    def _evaluate(self) -> tuple[float, bool, str, dict[str, Any]]:
        hits = self.counter.hits
        resting = np.linalg.norm(self.tcp_velocity()) < REST_SPEED
        target = self.target_hits
        success = (
            hits == target
            and not self.counter.active
            and self.counter.quiet_for >= REST_TIME
            and resting
        )
        # "fourth hit" for the three-strike task, as before counts existed
        failure = f"{_ORDINALS[target]} hit" if hits > target else ""
        terminated = success or bool(failure)
        info = {
            "success": bool(success),
            "hits": int(hits),
            "target_hits": int(target),
            "head_force": self.head_force,
        }
        return float(success), terminated, failure, info

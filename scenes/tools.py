"""Tools built from primitive geoms, in TCP coordinates (z up when the tool points down).

Concave meshes collide as their convex hulls in MuJoCo, so the ladle's bowl is a disc and a
ring of tilted boxes rather than a mesh.
"""

from __future__ import annotations

import mujoco
import numpy as np

from scenes.world import tool_spec

BOX = mujoco.mjtGeom.mjGEOM_BOX
CAPSULE = mujoco.mjtGeom.mjGEOM_CAPSULE
CYLINDER = mujoco.mjtGeom.mjGEOM_CYLINDER
SPHERE = mujoco.mjtGeom.mjGEOM_SPHERE

LADLE_RADIUS = 0.065  # inner radius of the bowl floor (m)
LADLE_WALL = 0.03  # wall height (m)
LADLE_HANDLE = 0.26  # flange height above the bowl floor (m)
LADLE_SEGMENTS = 14
STICK_LENGTH = 0.30  # flange to tip centre (m)
STICK_TIP_RADIUS = 0.014

_STEEL = [0.75, 0.76, 0.8, 1.0]
_WOOD = [0.78, 0.6, 0.38, 1.0]


def ladle() -> tuple[mujoco.MjSpec, mujoco.MjsBody]:
    """A ladle: flat round bowl with a flared wall; the TCP is the centre of the bowl floor.

    The handle rises from the bowl's -x rim to the flange, so the bowl leads along +x.
    """
    handle_x = -(LADLE_RADIUS + 0.012)
    spec, body = tool_spec("ladle", flange_in_tcp=np.array([handle_x, 0.0, LADLE_HANDLE]))
    body.add_site(name="tcp", size=[0.006, 0.0, 0.0], rgba=[1, 0, 0, 0.5], group=4)
    body.add_geom(
        name="ladle_floor",
        type=CYLINDER,
        size=[LADLE_RADIUS + 0.004, 0.003, 0.0],
        pos=[0, 0, -0.003],
        rgba=_STEEL,
        mass=0.05,
    )
    tilt = 0.35  # the wall leans outwards, which lets the duck slide in
    for i in range(LADLE_SEGMENTS):
        angle = 2 * np.pi * i / LADLE_SEGMENTS
        half_width = (LADLE_RADIUS + 0.01) * np.pi / LADLE_SEGMENTS * 1.15
        radial = LADLE_RADIUS + 0.004 + np.sin(tilt) * LADLE_WALL / 2
        quat = np.zeros(4)
        # box x along the radius, y tangential, z up; then tilt about the tangential axis
        mujoco.mju_euler2Quat(quat, np.array([0.0, -tilt, angle]), "xyz")
        body.add_geom(
            name=f"ladle_wall{i}",
            type=BOX,
            size=[0.0025, half_width, LADLE_WALL / 2],
            pos=[radial * np.cos(angle), radial * np.sin(angle), LADLE_WALL / 2 * np.cos(tilt)],
            quat=quat,
            rgba=_STEEL,
            mass=0.005,
        )
    body.add_geom(
        name="ladle_handle",
        type=CAPSULE,
        size=[0.008, 0.0, 0.0],
        fromto=[handle_x, 0, LADLE_WALL, handle_x, 0, LADLE_HANDLE - 0.005],
        rgba=[0.2, 0.2, 0.22, 1.0],
        mass=0.08,
    )
    return spec, body


def drumstick() -> tuple[mujoco.MjSpec, mujoco.MjsBody]:
    """A straight wooden drumstick along the flange axis; the TCP is the centre of its tip."""
    spec, body = tool_spec("drumstick", flange_in_tcp=np.array([0.0, 0.0, STICK_LENGTH]))
    body.add_site(name="tcp", size=[0.006, 0.0, 0.0], rgba=[1, 0, 0, 0.5], group=4)
    body.add_geom(
        name="stick_shaft",
        type=CAPSULE,
        size=[0.008, 0.0, 0.0],
        fromto=[0, 0, 0.01, 0, 0, STICK_LENGTH - 0.005],
        rgba=_WOOD,
        mass=0.05,
    )
    body.add_geom(
        name="stick_tip",
        type=SPHERE,
        size=[STICK_TIP_RADIUS, 0.0, 0.0],
        rgba=_WOOD,
        mass=0.01,
    )
    return spec, body

"""A small water model for a floating duck: buoyancy, drag, a drifting current and a wake.

MuJoCo's built-in fluid forces give drag but no buoyancy and no free surface, so a duck would
sink. This model adds, on the duck body only:

- buoyancy: a regular grid of points fills the duck's volume; each point below the surface
  pushes up with rho * g * (its share of the volume), applied at the point, so a tilted duck
  rights itself (a random grid gave a false tilt);
- drag: written into the duck's free-joint damping, scaled by the submerged fraction, with
  the water's velocity fed in as a force (explicit quadratic drag diverged; joint damping is
  integrated implicitly and stays stable);
- current: a few cm/s whose direction drifts slowly, weakened near the tank walls so the duck
  does not pin itself against one;
- wake: water near the moving ladle bowl follows it, so a ladle entering the water pushes
  the duck.

`apply` is called at 100 Hz (every 5 physics steps), which is as stable as every step.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import mujoco
import numpy as np

GRAVITY = 9.81
WATER_DENSITY = 1000.0


@dataclass
class WaterParams:
    """Constants of the water model (SI units)."""

    linear_drag: float = 0.25  # N s/m per fully submerged duck, horizontal
    vertical_drag: float = 0.6  # N s/m, damps bobbing
    angular_drag: float = 2e-4  # N m s/rad
    air_drag: float = 0.002  # N s/m when out of the water
    wall_margin: float = 0.18  # m: the current towards a wall fades within this distance...
    wall_keep: float = 0.10  # m: ...and is gone at this distance of the duck from the wall
    wake_gain: float = 0.6  # fraction of the bowl's speed the water takes on near it
    wake_radius: float = 0.07  # m, Gaussian falloff of the wake around the bowl
    wake_push: float = 0.3  # radial push per m/s of the bowl moving down into the water


class WaterModel:
    """Forces of the water on the duck body.

    Args:
        model: compiled model holding a free-floating body `duck_body`.
        duck_body: name of the duck body.
        points: (P, 3) regular grid of points inside the duck, in the body frame.
        volume: total displaced volume of the duck (m^3).
        surface_z: height of the water surface (m).
        bounds: (2, 2) inner x/y bounds of the tank [[xmin, ymin], [xmax, ymax]].
        bowl_site: site at the centre of the ladle's bowl (wake source).
    """

    def __init__(
        self,
        model: mujoco.MjModel,
        duck_body: str,
        points: np.ndarray,
        volume: float,
        surface_z: float,
        bounds: np.ndarray,
        bowl_site: str,
        spacing: float,
        params: WaterParams | None = None,
    ) -> None:
        self.model = model
        self.body_id = model.body(duck_body).id
        joint = model.body_jntadr[self.body_id]
        self.dof = model.jnt_dofadr[joint]
        self.qpos_adr = model.jnt_qposadr[joint]
        self.points = np.asarray(points, dtype=np.float64)
        self.point_force = WATER_DENSITY * GRAVITY * volume / len(self.points)
        self.spacing = spacing
        self.surface_z = surface_z
        self.bounds = np.asarray(bounds, dtype=np.float64)
        self.bowl_site = model.site(bowl_site).id
        self.params = params or WaterParams()
        self.current_speed = 0.0
        self.current_angle = 0.0
        self.current_turn = 0.0
        self.submerged = 0.0
        self.water_velocity = np.zeros(3)

    def reset(self, rng: np.random.Generator) -> None:
        """A new current: 1-2.5 cm/s in a random direction turning by up to 0.15 rad/s."""
        self.current_speed = rng.uniform(0.01, 0.025)
        self.current_angle = rng.uniform(-np.pi, np.pi)
        self.current_turn = rng.uniform(-0.15, 0.15)

    def current_at(self, xy: np.ndarray) -> np.ndarray:
        """(3,) velocity of the current at a horizontal position, fading towards walls."""
        vel = [
            self.current_speed * math.cos(self.current_angle),
            self.current_speed * math.sin(self.current_angle),
        ]
        margin, keep = self.params.wall_margin, self.params.wall_keep
        for axis in range(2):
            # The water slows towards a wall, so a duck is not pinned where no ladle fits.
            if vel[axis] < 0:
                room = float(xy[axis]) - self.bounds[0, axis]
            else:
                room = self.bounds[1, axis] - float(xy[axis])
            vel[axis] *= min(max((room - keep) / (margin - keep), 0.0), 1.0)
        return np.array([vel[0], vel[1], 0.0])

    def apply(self, data: mujoco.MjData, dt: float) -> None:
        """Advance the current by dt and write this instant's water forces into data/model."""
        p = self.params
        body = self.body_id
        self.current_angle += self.current_turn * dt
        rot = data.xmat[body].reshape(3, 3)
        centre = data.xpos[body]
        world_points = self.points @ rot.T
        world_points += centre
        # Each point is a cell of height `spacing`: partly wet cells give a smooth force.
        wet = (self.surface_z - world_points[:, 2]) * (1.0 / self.spacing) + 0.5
        np.clip(wet, 0.0, 1.0, out=wet)
        self.submerged = submerged = float(wet.mean())

        wrench = np.zeros(6)
        if submerged > 0:
            # Buoyancy is vertical: r x (0, 0, f) = (r_y f, -r_x f, 0), summed over points.
            lift = self.point_force * wet
            arm = world_points - data.xipos[body]
            wrench[2] = lift.sum()
            wrench[3] = arm[:, 1] @ lift
            wrench[4] = -(arm[:, 0] @ lift)

        water = self.current_at(centre) + self._wake(data, centre)
        self.water_velocity = water
        drag = submerged * p.linear_drag
        # Damping acts on the duck's own velocity; adding drag * v_water makes it relative.
        wrench[0] = drag * water[0]
        wrench[1] = drag * water[1]
        damping = self.model.dof_damping
        dof = self.dof
        damping[dof] = damping[dof + 1] = drag + p.air_drag
        damping[dof + 2] = submerged * p.vertical_drag + p.air_drag
        damping[dof + 3 : dof + 6] = p.angular_drag
        data.xfrc_applied[body] = wrench

    def _wake(self, data: mujoco.MjData, centre: np.ndarray) -> np.ndarray:
        p = self.params
        bowl = data.site_xpos[self.bowl_site]
        if bowl[2] > self.surface_z + 0.01:
            return np.zeros(3)
        vel = np.zeros(6)
        mujoco.mj_objectVelocity(self.model, data, mujoco.mjtObj.mjOBJ_SITE, self.bowl_site, vel, 0)
        offset = centre[:2] - bowl[:2]
        dist = math.hypot(offset[0], offset[1])
        weight = math.exp(-0.5 * (dist / p.wake_radius) ** 2)
        wake = np.zeros(3)
        wake[:2] = p.wake_gain * weight * vel[3:5]
        if vel[5] < 0 and dist > 1e-6:
            wake[:2] += p.wake_push * weight * (-vel[5]) * offset / dist
        return wake

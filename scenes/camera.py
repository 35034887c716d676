"""The policy's eye: a fixed RGB camera rendered offscreen, kept fast on a CPU.

Shadows and reflections are switched off (with shadows, software OpenGL drops from about
80 to under 30 frames a second for this scene). Set `MUJOCO_GL=egl` on a machine without a
display. An OpenGL context belongs to the thread that created it, so the renderer is made on
the first `render` call, in the thread that renders.
"""

from __future__ import annotations

import mujoco
import numpy as np


class Camera:
    """Offscreen renderer for one named camera.

    Args:
        model: the compiled model.
        camera: name of a camera in the model.
        size: side of the square image in pixels.
    """

    def __init__(self, model: mujoco.MjModel, camera: str, size: int) -> None:
        self.model = model
        self.camera = camera
        self.size = size
        self._renderer: mujoco.Renderer | None = None
        self._option = mujoco.MjvOption()

    def render(self, data: mujoco.MjData) -> np.ndarray:
        """(size, size, 3) uint8 image of the current state."""
        if self._renderer is None:
            self._renderer = mujoco.Renderer(self.model, self.size, self.size)
            flags = self._renderer.scene.flags
            flags[mujoco.mjtRndFlag.mjRND_SHADOW] = False
            flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = False
            flags[mujoco.mjtRndFlag.mjRND_SKYBOX] = False
        self._renderer.update_scene(data, camera=self.camera, scene_option=self._option)
        return self._renderer.render().copy()

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

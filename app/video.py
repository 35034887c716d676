"""Videos of evaluation trials: what the policy saw beside what happened, one MP4 per trial.

`diffcontrol eval --video DIR` records every trial it runs: on the left the policy camera (the
frame a replan reads, the occluder board included when the camera is blocked), on the right a
scene view from across the tank in which the board is drawn transparent so that the tank
stays visible, and under both a timeline of the episode with the perturbations marked (the
steps with the camera blocked in red, a duck move as a yellow tick) and a cursor.

A `TrialVideo` is an `app.episode.Episode` observer; the episode must render every step
(`render_every_step=True`, which `record_episode` sets) so that each video frame shows its own
step. Frames are kept until the episode ends (the timeline needs its length) and then written
with OpenCV's MP4 writer at the control rate (10 frames a second).
"""

from __future__ import annotations

from pathlib import Path

import cv2
import mujoco
import numpy as np

#: video frames per second: one per control step (10 Hz).
FPS = 10
#: side of each of the two panels, in pixels.
PANEL = 288
TIMELINE_H = 34
HEADER_H = 26
#: how long the final frame is held, in frames.
HOLD_FRAMES = 15
#: scene view: the point it looks at (tank centre, m), distance (m), azimuth and elevation
#: (degrees): from the side of the tank, the arm on the left, unlike the policy camera.
SCENE_LOOKAT = (0.55, 0.0, 0.06)
SCENE_DISTANCE = 1.25
SCENE_AZIMUTH = 90.0
SCENE_ELEVATION = -32.0
#: opacity of the occluder board in the scene view.
BOARD_ALPHA = 0.25
# BGR colours (OpenCV)
RED = (40, 40, 220)
YELLOW = (0, 210, 255)
GREEN = (60, 180, 60)
WHITE = (255, 255, 255)
GREY = (90, 90, 90)
DARK = (30, 30, 30)


class SceneView:
    """An offscreen renderer of the whole scene from a fixed viewpoint (not the policy's)."""

    def __init__(self, model: mujoco.MjModel, size: int = PANEL) -> None:
        self.model = model
        self.size = size
        self._renderer: mujoco.Renderer | None = None
        self.camera = mujoco.MjvCamera()
        self.camera.type = mujoco.mjtCamera.mjCAMERA_FREE
        self.camera.lookat[:] = SCENE_LOOKAT
        self.camera.distance = SCENE_DISTANCE
        self.camera.azimuth = SCENE_AZIMUTH
        self.camera.elevation = SCENE_ELEVATION
        self._board = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "occluder_board")

    def render(self, data: mujoco.MjData) -> np.ndarray:
        """(size, size, 3) uint8 RGB."""
        if self._renderer is None:
            self._renderer = mujoco.Renderer(self.model, self.size, self.size)
            self._renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = False
        self._renderer.update_scene(data, camera=self.camera)
        scene = self._renderer.scene
        for i in range(scene.ngeom):
            geom = scene.geoms[i]
            if geom.objtype == mujoco.mjtObj.mjOBJ_GEOM and geom.objid == self._board:
                geom.rgba[3] = BOARD_ALPHA
        return self._renderer.render().copy()

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None


class TrialVideo:
    """Records one episode (as its observer) and writes it with `write`.

    Args:
        env: the episode's env (its model and data are rendered for the scene view).
        title: text at the top left of every frame (e.g. "diff_control  seed 10003").
    """

    def __init__(self, env, title: str) -> None:
        self.env = env
        self.title = title
        self.scene = SceneView(env.unwrapped.model)
        self.policy_frames: list[np.ndarray] = []
        self.scene_frames: list[np.ndarray] = []
        self.steps: list[int] = []
        self.occluded: list[bool] = []
        self.moves: list[int] = []
        self._applied = 0

    def __call__(self, event) -> None:
        """An `app.episode.StepEvent`: one video frame."""
        self.policy_frames.append(np.asarray(event.obs["image"]).copy())
        self.scene_frames.append(self.scene.render(self.env.unwrapped.data))
        self.steps.append(int(event.step))
        self.occluded.append(bool(event.occluded))

    def write(self, path: str | Path, result) -> Path:
        """Write the MP4 for the finished episode (`result`, its `EpisodeResult`)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        moves = [p["step"] for p in result.perturbations if p["kind"] == "move_duck"]
        if result.success:
            verdict, colour = "success", GREEN
        else:
            verdict, colour = f"failed: {result.failure or 'unknown'}", RED
        total = max(self.steps[-1], 1) if self.steps else 1
        width = 2 * PANEL
        height = HEADER_H + PANEL + TIMELINE_H
        writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), FPS, (width, height))
        if not writer.isOpened():
            raise OSError(f"OpenCV could not open {path} for writing an MP4.")
        try:
            for i, (left, right) in enumerate(
                zip(self.policy_frames, self.scene_frames, strict=True)
            ):
                last = i == len(self.policy_frames) - 1
                frame = self._frame(left, right, i, total, moves, verdict if last else None, colour)
                for _ in range(HOLD_FRAMES if last else 1):
                    writer.write(frame)
        finally:
            writer.release()
        self.scene.close()
        return path

    def _frame(self, policy_rgb, scene_rgb, i, total, moves, verdict, colour) -> np.ndarray:
        step, blocked = self.steps[i], self.occluded[i]
        canvas = np.full((HEADER_H + PANEL + TIMELINE_H, 2 * PANEL, 3), DARK, np.uint8)
        left = cv2.resize(policy_rgb, (PANEL, PANEL), interpolation=cv2.INTER_NEAREST)
        canvas[HEADER_H : HEADER_H + PANEL, :PANEL] = left[:, :, ::-1]
        canvas[HEADER_H : HEADER_H + PANEL, PANEL:] = scene_rgb[:, :, ::-1]
        text = f"{self.title}  step {step}"
        cv2.putText(canvas, text, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, WHITE, 1, cv2.LINE_AA)
        label_y = HEADER_H + 16
        cv2.putText(canvas, "policy camera", (6, label_y), cv2.FONT_HERSHEY_SIMPLEX, 0.45, WHITE, 1)
        cv2.putText(canvas, "scene", (PANEL + 6, label_y), cv2.FONT_HERSHEY_SIMPLEX, 0.45, WHITE, 1)
        if blocked:
            cv2.rectangle(canvas, (0, HEADER_H), (PANEL - 1, HEADER_H + PANEL - 1), RED, 3)
            cv2.putText(
                canvas,
                "CAMERA BLOCKED",
                (10, HEADER_H + PANEL - 14),
                cv2.FONT_HERSHEY_SIMPLEX,
                0.55,
                RED,
                2,
            )
        if any(0 <= step - m < 10 for m in moves):
            cv2.putText(
                canvas,
                "duck moved",
                (PANEL + 6, HEADER_H + PANEL - 10),
                cv2.FONT_HERSHEY_SIMPLEX,
                0.55,
                YELLOW,
                2,
            )
        if verdict is not None:
            cv2.putText(canvas, verdict, (PANEL + 6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, colour, 1)
        self._timeline(canvas, step, total, moves)
        return canvas

    def _timeline(self, canvas, step, total, moves) -> None:
        top = HEADER_H + PANEL + 8
        bottom = top + TIMELINE_H - 16
        x0, x1 = 8, canvas.shape[1] - 8

        def x_of(s: int) -> int:
            return int(round(x0 + (x1 - x0) * s / total))

        cv2.rectangle(canvas, (x0, top), (x1, bottom), GREY, -1)
        for s, blocked in zip(self.steps, self.occluded, strict=True):
            if blocked:
                cv2.rectangle(canvas, (x_of(s - 1), top), (x_of(s), bottom), RED, -1)
        for m in moves:
            cv2.line(canvas, (x_of(m), top - 4), (x_of(m), bottom + 4), YELLOW, 2)
        cv2.line(canvas, (x_of(step), top - 5), (x_of(step), bottom + 5), WHITE, 2)


def video_name(method: str, seed: int) -> str:
    return f"{method}_seed{seed}.mp4"


def record_episode(env, driver, seed: int, out_dir: str | Path, **episode_kwargs):
    """Run one `app.episode.Episode` with a `TrialVideo` observer and write its MP4 into
    `out_dir`. Returns (EpisodeResult, path of the video)."""
    from app.episode import Episode

    video = TrialVideo(env, f"{driver.name}  seed {seed}")
    episode = Episode(env, driver, seed, observer=video, render_every_step=True, **episode_kwargs)
    result = episode.run()
    path = video.write(Path(out_dir) / video_name(driver.name, seed), result)
    return result, path


def record_episodes(
    make_env,
    driver,
    seeds,
    out_dir: str | Path,
    *,
    instruction: str | None = None,
    perturbations=(),
    encoder=None,
    ground: bool = True,
    progress: bool = False,
    desc: str = "episodes",
):
    """`app.episode.run_episodes` with a video per trial: one `EpisodeResult` per seed, and
    `<out_dir>/<method>_seed<seed>.mp4` for each."""
    from tqdm.auto import tqdm

    env = make_env()
    try:
        return [
            record_episode(
                env,
                driver,
                seed,
                out_dir,
                instruction=instruction,
                encoder=encoder,
                ground=ground,
                perturbations=perturbations,
            )[0]
            for seed in tqdm(seeds, desc=desc, disable=not progress)
        ]
    finally:
        env.close()

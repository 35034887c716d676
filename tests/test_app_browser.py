"""The web app in a real browser: Debian's chromium driven by playwright, headless.

The page renders through SwiftShader (no GPU), which is slow while the server streams, so
the app streams at 1 Hz here. viser's <label> does not point at its input, so inputs are
found through their row. Small untrained policies (tests/test_app.py's) stand in for the
checkpoints. Screenshots are kept in test-artifacts/browser/.
"""

from __future__ import annotations

import io
import time
from pathlib import Path

import numpy as np
import pytest

from app.web.browser import CHROMIUM, CHROMIUM_ARGS  # noqa: E402

if not CHROMIUM.exists():
    pytest.skip(
        "Debian's chromium is not installed (/usr/bin/chromium); "
        "./install.sh --test or apt-get install chromium installs it",
        allow_module_level=True,
    )
playwright_api = pytest.importorskip("playwright.sync_api", reason="pip install playwright")

from test_app import fake_availability, loader  # noqa: E402

from app.web.policies import PolicyBook  # noqa: E402
from app.web.server import DemoApp, duck_position  # noqa: E402

pytestmark = pytest.mark.browser
ARTIFACTS = Path(__file__).resolve().parent.parent / "test-artifacts" / "browser"
VIEWPORT = {"width": 960, "height": 640}


@pytest.fixture(scope="module")
def app():
    app = DemoApp(
        task="duck",
        port=0,
        stream_hz=1.0,
        policies=PolicyBook(availability=fake_availability, loader=loader),
    )
    yield app
    app.stop()


@pytest.fixture(scope="module")
def page(app):
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    with playwright_api.sync_playwright() as p:
        browser = p.chromium.launch(
            executable_path=str(CHROMIUM), headless=True, args=CHROMIUM_ARGS
        )
        page = browser.new_page(viewport=VIEWPORT)
        page.set_default_timeout(180_000)
        page.goto(f"http://127.0.0.1:{app.port}/")
        page.get_by_role("button", name="Run").wait_for()
        yield page
        browser.close()


def row(page, label: str):
    """The panel row whose label reads `label` (label -> <p> -> label column -> row)."""
    return page.get_by_text(label, exact=True).locator("xpath=../../..")


def png_pixels(png: bytes) -> np.ndarray:
    from PIL import Image

    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB"))


def wait_for(predicate, timeout: float = 120.0, what: str = "condition") -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return
        time.sleep(0.2)
    raise AssertionError(f"timed out waiting for {what}")


def test_page_loads_and_the_3d_view_is_drawn(app, page):
    page.locator("canvas").first.wait_for()
    client = next(iter(app.server.get_clients().values()), None)
    assert client is not None, "the page did not connect to the server"
    time.sleep(3)  # meshes arrive over the websocket, then SwiftShader draws them
    shot = page.locator("canvas").first.screenshot(path=str(ARTIFACTS / "page.png"))
    pixels = png_pixels(shot)
    colours = np.unique(pixels.reshape(-1, 3) // 16, axis=0)
    # A blank or one-colour canvas has a handful of colours; the robot, tank and table many.
    assert len(colours) > 40, f"the 3D view looks blank ({len(colours)} colours)"
    assert pixels.std() > 10


def by_handle(page, handle):
    """The page element of a viser GUI handle (viser gives it the handle's uuid as id)."""
    return page.locator(f"[id='{handle._impl.uuid}']")


def test_the_page_opens_on_diff_control_with_compare_and_an_instruction(app, page):
    """What a new user sees before touching anything: one click on Run shows the point."""
    panel = app.panel
    assert by_handle(page, panel.policy).input_value() == "Diff-Control"
    assert by_handle(page, panel.compare).is_checked()
    instruction = row(page, "Instruction").locator("input")
    assert instruction.input_value() == "scoop the duck out of the water"
    assert by_handle(page, panel.view).input_value() == "Close-up (side)"
    # The tab's camera is where the View says (a new tab gets the selected view too).
    client = next(iter(app.server.get_clients().values()))
    wanted = np.asarray(app.server.initial_camera.position)
    wait_for(
        lambda: np.linalg.norm(np.asarray(client.camera.position) - wanted) < 1e-3,
        what="the page's camera at the close-up",
    )
    # The robot camera starts on the first screen, without scrolling.
    image = page.get_by_text("Robot camera", exact=False).first
    assert image.bounding_box()["y"] < VIEWPORT["height"]


# The uPlot charts the page has drawn, as viser's own test hooks expose them.
_PLOTS_JS = """() => {
    const plots = (window.__viserTestpoints || {}).uplots || {};
    return Object.values(plots).map(p => ({
        series: p.chart.series.length,
        points: p.chart.data.length > 1 ? p.chart.data[1].length : 0,
        finite: p.chart.data.slice(1)
            .reduce((n, s) => n + Array.from(s).filter(v => Number.isFinite(v)).length, 0),
    }));
}"""


def test_the_plot_receives_the_sampled_windows_during_a_run(app, page):
    panel, session = app.panel, app.session
    panel.samples.value = 3
    panel.compare.value = True
    panel.policy.value = "Diff-Control"
    panel.instruction.value = "scoop the duck out of the water"
    assert panel.on_run(), panel.feedback.content

    def drawn() -> bool:
        plan = session.frame.plan
        return plan is not None and plan.compare_samples is not None and len(plan.samples) == 3

    wait_for(drawn, timeout=180, what="a replan with Compare's windows")
    panel.pause.value = True
    session.sync()
    # x axis + 3 Diff-Control + 3 Diffusion Policy windows, W = 16 steps each.
    wait_for(
        lambda: any(p["series"] == 7 and p["points"] == 16 for p in page.evaluate(_PLOTS_JS)),
        timeout=180,
        what="the page's plot to hold both methods' windows",
    )
    plot = next(p for p in page.evaluate(_PLOTS_JS) if p["series"] == 7)
    assert plot["finite"] == 6 * 16
    page.screenshot(path=str(ARTIFACTS / "plot.png"))
    panel.reset.value = True
    session.sync()


def test_typing_an_instruction_and_pressing_run_starts_a_run(app, page):
    # The scripted expert: the untrained stand-in policies could end a run at once.
    app.panel.policy.value = "Expert"
    box = row(page, "Instruction").locator("input")
    box.fill("scoop the duck out of the water")
    box.press("Enter")
    wait_for(
        lambda: app.panel.instruction.value == "scoop the duck out of the water",
        what="the text to arrive",
    )
    page.get_by_role("button", name="Run").click()
    wait_for(lambda: app.session.steps > 0, what="the run to start")
    status = row(page, "Status").locator("input")
    wait_for(lambda: status.input_value() in ("running", "success"), what="the page to say running")


# Reads the pixels of the camera <img> through a 2D canvas: no WebGL frame needed, which is
# much faster than a screenshot under SwiftShader.
_IMG_PIXELS_JS = """img => {
    const c = document.createElement('canvas');
    c.width = img.naturalWidth; c.height = img.naturalHeight;
    const ctx = c.getContext('2d');
    ctx.drawImage(img, 0, 0);
    return Array.from(ctx.getImageData(0, 0, c.width, c.height).data);
}"""


def _camera_image(page) -> np.ndarray:
    image = page.get_by_text("Robot camera", exact=False).first.locator("xpath=..").locator("img")
    size = image.evaluate("img => [img.naturalHeight, img.naturalWidth]")
    rgba = np.array(image.evaluate(_IMG_PIXELS_JS), dtype=np.uint8)
    return rgba.reshape(size[0], size[1], 4)[..., :3]


def test_occlude_camera_changes_the_camera_image(app, page):
    before = _camera_image(page)
    row(page, "Occlude camera").locator("input").check()
    wait_for(lambda: app.session.frame.occluded, what="the occluder to move")

    def changed() -> bool:
        after = _camera_image(page)
        return (
            after.shape == before.shape
            and np.abs(after.astype(int) - before.astype(int)).mean() > 20
        )

    wait_for(changed, what="the camera image in the page to change")
    # Opaque to the policy's camera (it shows the board), see-through in the 3D view.
    occluder = app.scene.body_frame("occluder").name
    opacity = page.evaluate(
        """prefix => Object.entries(window.__viserSceneTree.getState())
            .filter(([name, node]) => name.startsWith(prefix + "/mesh"))
            .map(([name, node]) => node.message.props.opacity)""",
        occluder,
    )
    assert opacity and all(o is not None and 0 < o < 0.5 for o in opacity), opacity
    assert "BLOCKED" in page.get_by_text("Robot camera", exact=False).first.inner_text()
    from PIL import Image

    Image.fromarray(_camera_image(page)).save(ARTIFACTS / "camera-occluded.png")
    app.panel.occlude.value = False  # from Python: a click costs seconds under SwiftShader
    app.session.sync()


def _project(client, canvas_box, point: np.ndarray) -> tuple[float, float]:
    """Page pixel of a world point seen by the client's camera (three.js conventions)."""
    cam = client.camera
    position, look_at, up = (
        np.asarray(v, dtype=float) for v in (cam.position, cam.look_at, cam.up_direction)
    )
    forward = (look_at - position) / np.linalg.norm(look_at - position)
    right = np.cross(forward, up)
    right /= np.linalg.norm(right)
    true_up = np.cross(right, forward)
    d = np.asarray(point, dtype=float) - position
    depth = d @ forward
    tan = np.tan(cam.fov / 2)
    aspect = canvas_box["width"] / canvas_box["height"]
    x_ndc = (d @ right) / (depth * tan * aspect)
    y_ndc = (d @ true_up) / (depth * tan)
    return (
        canvas_box["x"] + (x_ndc + 1) / 2 * canvas_box["width"],
        canvas_box["y"] + (1 - y_ndc) / 2 * canvas_box["height"],
    )


def test_dragging_the_duck_gizmo_moves_the_duck(app, page):
    app.panel.reset.value = True  # a fresh, still episode: the duck stays where it is put
    session = app.session
    env = session.env.unwrapped
    start = duck_position(env)
    client = next(iter(app.server.get_clients().values()))
    # Look down at the duck from the far side of the tank (the arm is behind it), close by
    # so the gizmo is large on screen.
    eye = start + np.array([0.4, 0.0, 0.4])
    # Twice: a camera report the page sent before the first move (the Reset aimed the cameras
    # at the new episode) can arrive after it and put the server's record back.
    for _ in range(2):
        client.camera.look_at = start
        client.camera.position = eye
        time.sleep(3)
    wait_for(
        lambda: np.linalg.norm(np.asarray(client.camera.position) - eye) < 1e-3,
        what="the browser camera to move",
    )
    time.sleep(1)
    box = page.locator("canvas").first.bounding_box()
    scale = app.duck_gizmo.scale
    # Grab the gizmo's y arrow two thirds along, pull it 6 cm further along y.
    grab = _project(client, box, start + np.array([0.0, 0.65 * scale, 0.0]))
    drop = _project(client, box, start + np.array([0.0, 0.65 * scale + 0.06, 0.0]))
    page.mouse.move(*grab)
    page.mouse.down()
    for alpha in np.linspace(0.2, 1.0, 5):
        page.mouse.move(
            grab[0] + alpha * (drop[0] - grab[0]), grab[1] + alpha * (drop[1] - grab[1])
        )
        time.sleep(0.1)
    page.mouse.up()
    page.screenshot(path=str(ARTIFACTS / "drag.png"))
    wait_for(
        lambda: duck_position(env)[1] > start[1] + 0.02,
        timeout=120,
        what="the duck to move in the simulation",
    )
    moved = duck_position(env) - start
    assert abs(moved[0]) < 0.02, f"dragging along y moved the duck along x: {moved}"
    page.screenshot(path=str(ARTIFACTS / "after-drag.png"))


def test_two_tabs_watch_and_drive_the_same_simulation(app, page):
    """A second tab joins the running server, its panel edits reach the first tab, and closing
    it leaves the server and the first tab working."""
    app.panel.policy.value = "Expert"
    # Another window of the same browser (its own context, as a second user would have).
    second = page.context.browser.new_page(viewport=VIEWPORT)
    second.set_default_timeout(180_000)
    second.goto(f"http://127.0.0.1:{app.port}/")
    second.get_by_role("button", name="Run").wait_for()
    wait_for(lambda: len(app.server.get_clients()) == 2, what="the second tab to connect")
    text = "lift the rubber duck out of the tank with the ladle"
    box = row(second, "Instruction").locator("input")
    box.fill(text)
    box.press("Enter")
    wait_for(lambda: app.panel.instruction.value == text, what="the second tab's text to arrive")
    first_box = row(page, "Instruction").locator("input")
    wait_for(lambda: first_box.input_value() == text, what="the first tab to show the same text")
    second.get_by_role("button", name="Run").click()
    wait_for(lambda: app.session.steps > 0, what="the run started in the second tab")
    status = row(page, "Status").locator("input")
    wait_for(
        lambda: status.input_value() in ("running", "success"),
        what="the first tab to say running",
    )
    second.screenshot(path=str(ARTIFACTS / "second-tab.png"))
    second.close()
    wait_for(lambda: len(app.server.get_clients()) == 1, what="the server to drop the closed tab")
    steps = app.session.steps
    wait_for(
        lambda: app.session.steps > steps or status.input_value() == "success",
        what="the run to go on after the second tab closed",
    )

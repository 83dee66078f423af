"""End to end in a real browser: train a tiny field with the viewer on, click prompts in headless Chromium, Segment.

The trainer runs here, in-process, as `ns-train ipens-lite --vis viewer` would (same config,
same Trainer, same viewer); so the test can look inside the pipeline afterwards. Chromium is
Debian's (`apt-get install chromium`), driven by Playwright's Python package; nothing is
downloaded. Everything listens on 127.0.0.1 only.
"""

from __future__ import annotations

import os
import shutil
import socket
import time
from pathlib import Path
from typing import Callable

import numpy as np
import pytest

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
pytestmark = pytest.mark.slow

if not Path(CHROMIUM).is_file():
    pytest.skip("Debian's chromium is not installed (apt-get install -y chromium)", allow_module_level=True)
playwright_sync = pytest.importorskip("playwright.sync_api", reason="playwright is not installed (pip install playwright)")

CHROMIUM_FLAGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
    "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader",
]
TRAIN_STEPS = int(os.environ.get("IPENS_VIEWER_TEST_STEPS", "300"))
"""Training steps of the tiny field (the environment variable only shortens debugging runs)."""
VIEWPORT = {"width": 1280, "height": 720}


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def wait_for(condition: Callable[[], bool], timeout_s: float, what: str) -> None:
    deadline = time.time() + timeout_s
    while not condition():
        if time.time() > deadline:
            raise AssertionError(f"timed out after {timeout_s:.0f} s waiting for {what}")
        time.sleep(0.2)


def dark_region_clicks(image_path: Path) -> np.ndarray:
    """[2, 2] pixels (x, y) well inside the largest dark region of the lower half of a photo (the pot)."""
    import cv2

    image = cv2.imread(str(image_path))
    dark = (image.max(axis=-1) < 50).astype(np.uint8)
    dark[: image.shape[0] // 2] = 0
    count, labels, stats, _ = cv2.connectedComponentsWithStats(dark)
    assert count > 1, f"no dark region in {image_path}"
    largest = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    region = np.pad((labels == largest).astype(np.uint8), 1)  # the image border is not inside
    inside = cv2.distanceTransform(region, cv2.DIST_L2, 3)[1:-1, 1:-1]
    first = np.unravel_index(np.argmax(inside), inside.shape)
    rows, cols = np.nonzero(inside >= 0.5 * inside.max())
    far = np.argmax((rows - first[0]) ** 2 + (cols - first[1]) ** 2)
    return np.asarray([[first[1] + 0.5, first[0] + 0.5], [cols[far] + 0.5, rows[far] + 0.5]])


def instance_share(png: bytes, rgb: tuple, box: dict) -> float:
    """Share of the 3D view's pixels that look like `ipens_instances` of colour `rgb`.

    The model paints a target's rays 0.75 * colour + 0.25 * render, so such a pixel minus
    0.75 * colour lies in [0, 64] in every channel (a little slack for compression).
    """
    import cv2

    image = cv2.imdecode(np.frombuffer(png, dtype=np.uint8), cv2.IMREAD_COLOR)[..., ::-1].astype(np.float32)
    x0, y0 = int(box["x"]), int(box["y"])
    view = image[y0 : y0 + int(box["height"]), x0 : x0 + int(box["width"])]
    rest = view - 0.75 * np.asarray(rgb, dtype=np.float32)
    return float(((rest >= -8) & (rest <= 72)).all(axis=-1).mean())


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory):
    """A tiny rice scene, trained for a few steps by IPENSTrainer with the viewer on (no prompts file)."""
    from nerfstudio.scripts.train import _set_random_seed

    from ipens_plugin.method_configs.ipens_methods import ipens_lite_trainer_config
    from ipens_plugin.synth import generate_scene

    root = tmp_path_factory.mktemp("viewer")
    scene = root / "scene"
    generate_scene(scene, "rice", 0, 12, 256, 192)  # at 128x96 a pixel spans more than the weight-free voxel
    config = ipens_lite_trainer_config()
    config.data = scene
    config.pipeline.datamanager.data = scene
    config.output_dir = root / "outputs"
    config.max_num_iterations = TRAIN_STEPS
    config.steps_per_save = TRAIN_STEPS
    config.pipeline.model.mask_grid_resolution = 32
    config.pipeline.datamanager.train_num_rays_per_batch = 1024
    config.pipeline.model.proposal_warmup = 50
    config.viewer.websocket_host = "127.0.0.1"
    config.viewer.websocket_port = free_port()
    config.viewer.quit_on_train_completion = True
    config.set_timestamp()
    config.save_config()
    _set_random_seed(config.machine.seed)  # as ns-train does: the same tiny field every run
    trainer = config.setup(local_rank=0, world_size=1)
    trainer.setup()
    trainer.train()  # returns once trained; the viewer keeps serving
    yield trainer, scene
    trainer.viewer_state.viser_server.stop()


def test_click_segment_and_see_instances(trained, tmp_path: Path) -> None:
    from ipens_plugin.formats.palette import instance_colour
    from ipens_plugin.formats.prompts import load_prompts

    trainer, scene = trained
    pipeline = trainer.pipeline
    panel = pipeline.viewer_panel
    viewer = trainer.viewer_state
    assert panel.attached and pipeline.model.mask_grid.is_empty and pipeline.prompts is None
    frames = pipeline.views.frames
    width_px, height_px = frames.sizes_wh[0]
    cx, cy = frames.intrinsics[0, 2:4]
    # Two positive clicks on the pot, a large dark target a briefly trained field resolves (organs are
    # a few pixels wide at 128x96); found in the key frame's photo, deep inside the dark region.
    targets_px = dark_region_clicks(frames.image_path(0))
    with playwright_sync.sync_playwright() as play:
        browser = play.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_FLAGS, headless=True)
        try:
            page = browser.new_page(viewport=VIEWPORT)
            page.goto(f"http://127.0.0.1:{viewer.viser_server.get_port()}")
            wait_for(lambda: len(viewer.viser_server.get_clients()) == 1, 60, "the browser to connect")
            viewer.control_panel._max_res.value = 256  # full-resolution renders hold the model for long on 2 cores
            page.get_by_text("Label", exact=True).filter(visible=True).locator("xpath=following::input[1]").click()
            page.get_by_role("option", name="custom").click()
            custom = page.get_by_text("Custom label", exact=True).filter(visible=True).locator("xpath=following::input[1]")
            custom.fill("pot")
            custom.press("Enter")
            wait_for(lambda: panel._custom_label.value == "pot", 20, "the custom label")
            page.get_by_role("button", name="Add target").click()
            wait_for(lambda: panel.editor.active_id == 1, 20, "the new target")
            page.get_by_role("button", name="Positive clicks").click()
            wait_for(lambda: panel.click_mode == "positive", 20, "click mode")
            page.get_by_role("button", name="Go to key frame").click()
            time.sleep(3.0)  # the camera move reaches the browser
            # viser's 3D canvas (the other canvas is a full-page overlay that takes no pointer events)
            canvas = page.locator("canvas:not([style*='pointer-events: none'])").first.bounding_box()
            assert canvas is not None
            scale = canvas["height"] / height_px  # the view has the key frame's vertical field of view
            for n, (x, y) in enumerate(targets_px, start=1):
                page.mouse.click(
                    canvas["x"] + canvas["width"] / 2 + (x - cx) * scale,
                    canvas["y"] + canvas["height"] / 2 + (y - cy) * scale,
                )
                wait_for(
                    lambda: len(panel.editor.clicks) == n,
                    60,
                    f"click {n} to reach the panel (panel says: {panel.message!r}; "
                    f"viewer camera index {viewer.current_camera_idx})",
                )
            clicked = np.asarray([c.pixel for c in panel.editor.clicks])
            np.testing.assert_allclose(clicked, targets_px, atol=2.0)  # the canvas pixel is the key-frame pixel
            before = page.screenshot(path=str(tmp_path / "before.png"))
            page.get_by_role("button", name="Segment", exact=True).click()
            wait_for(lambda: panel.message.startswith(("Segment done", "**Segment")), 420, "Segment")
            assert panel.job_error is None, panel.job_error
            page.get_by_text("Segment done").wait_for(timeout=30_000)
            wait_for(lambda: viewer.control_panel.output_render == "ipens_instances", 60, "the instance render")
            time.sleep(8.0)  # a static render at full resolution reaches the browser
            after = page.screenshot(path=str(tmp_path / "instances.png"))
            page.get_by_role("button", name="Save prompts").click()
            wait_for(lambda: panel.message.startswith(("Saved", "**Save")), 20, "Save prompts")
        finally:
            browser.close()

    # The prompts reached the pipeline, and its grid was filled from them.
    assert pipeline.prompts is not None and pipeline.prompts.ids == [1]
    prompt = pipeline.prompts.targets[0].prompts[0]
    assert prompt.frame_index == 0 and prompt.point_labels.tolist() == [1, 1]
    grid = pipeline.model.mask_grid
    assert not grid.is_empty and grid.target_ids == [1] and grid.labels == ["pot"]
    assert float(grid.scores.max()) > 0
    # The screenshot shows the target in its colour where the plain render before (same view, same
    # click markers) did not.
    colour = instance_colour(1)
    gained = instance_share(after, colour, canvas) - instance_share(before, colour, canvas)
    assert gained > 0.002, f"only {gained:.4f} of the view turned to the instance colour"
    saved = load_prompts(Path(panel._prompts_path.value), frames.file_paths, frames.sizes_wh)
    np.testing.assert_allclose(saved.targets[0].prompts[0].points_px, prompt.points_px, atol=0.01)
    assert Path(panel._prompts_path.value).parent == Path(viewer.log_filename).parent
    print(f"screenshot: {tmp_path / 'instances.png'}")

"""The SSIM rear-frame finder (paper Algorithm 2) on plain and textured backgrounds.

Plain walls: orbits rendered by ipens_plugin/synth/orbit_render.py (the paper's booth). Textured
walls: the team's scene generator (ipens_plugin.synth), whose booth has colour-noise walls
for structure from motion, plus the textured variant of the local renderer.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from skimage.metrics import structural_similarity

from ipens_plugin.formats.prompts import FramePrompt, PromptSet, TargetPrompts
from ipens_plugin.prompting.rear_frames import (
    RearFrames,
    SmallFrame,
    batch_ssim,
    excess_green,
    find_rear_frames,
    rear_frames_without_prompts,
    select_rear_frames,
    ssim_map,
    vegetation_masks,
)
from ipens_plugin.prompting.rear_frames_cli import main as rear_main
from ipens_plugin.synth.orbit_render import circular_centre_deg, render_orbit


def run_centre_deg(rear: RearFrames, n_frames: int) -> float:
    """Orbit angle (degrees, relative to the reference) of the middle of first..last."""
    length = (rear.last - rear.first) % n_frames
    middle = rear.first + length / 2.0
    return ((middle - rear.reference) * 360.0 / n_frames) % 360.0


def angle_error_deg(angle: float, target: float = 180.0) -> float:
    return abs((angle - target + 180.0) % 360.0 - 180.0)


def test_ssim_matches_scikit_image():
    rng = np.random.default_rng(0)
    a = rng.random((60, 80)).astype(np.float32)
    a = (a + np.roll(a, 1, 0) + np.roll(a, 1, 1)) / 3
    b = np.clip(a + 0.15 * rng.standard_normal(a.shape), 0, 1).astype(np.float32)
    ref, full_map = structural_similarity(
        a, b, gaussian_weights=True, sigma=1.5, use_sample_covariance=False, data_range=1.0, full=True
    )
    np.testing.assert_allclose(ssim_map(a, b), full_map, atol=1e-4)
    assert float(ref) == pytest.approx(float(full_map[5:-5, 5:-5].mean()), abs=1e-6)  # its mean skips the window border
    np.testing.assert_allclose(ssim_map(a, a), 1.0, atol=1e-5)
    stack = np.stack([b, a, b[:, ::-1]], axis=-1)
    batched = batch_ssim(a, stack)
    assert batched[0] == pytest.approx(float(full_map.mean()), abs=1e-4)
    assert batched[1] == pytest.approx(1.0, abs=1e-5)
    mirrored = structural_similarity(
        a, np.ascontiguousarray(b[:, ::-1]), gaussian_weights=True, sigma=1.5, use_sample_covariance=False,
        data_range=1.0, full=True,
    )[1]
    assert batched[2] == pytest.approx(float(mirrored.mean()), abs=1e-4)
    many = np.repeat(stack[:, :, :1], 530, axis=2)  # more than OpenCV's 512 channels
    assert np.allclose(batch_ssim(a, many), batched[0], atol=1e-6)
    # silhouettes smaller than the 11-pixel window, which scikit-image refuses
    small = a[:9, :16]
    with pytest.raises(ValueError):
        structural_similarity(small, small, gaussian_weights=True, sigma=1.5, data_range=1.0)
    tiny = batch_ssim(small, np.stack([small, b[:9, :16]], axis=-1))
    assert tiny[0] == pytest.approx(1.0, abs=1e-5) and tiny[1] < 0.9


def test_excess_green_and_vegetation_masks():
    bgr = np.array([[[40, 160, 50], [120, 120, 120], [60, 80, 200]]], np.uint8)
    exg = excess_green(bgr)[0]
    assert exg[0] == pytest.approx((2 * 160 - 50 - 40) / 250, abs=1e-4)
    assert exg[1] == pytest.approx(0.0, abs=1e-4) and exg[2] < 0
    # a plant (excess green ~0.4) in front of grey walls (~-0.1), one Otsu threshold over all frames
    rng = np.random.default_rng(1)
    plants = [np.zeros((40, 60), bool) for _ in range(3)]
    for k, plant in enumerate(plants):
        plant[10:30, 20 + 5 * k : 35 + 5 * k] = True
    exg_frames = [np.where(p, rng.normal(0.4, 0.05, p.shape), rng.normal(-0.1, 0.03, p.shape)) for p in plants]
    frames = [SmallFrame(grey=np.zeros(e.shape, np.float32), exg=e.astype(np.float32)) for e in exg_frames]
    masks = vegetation_masks(frames)
    assert masks is not None
    for mask, plant in zip(masks, plants):
        np.testing.assert_array_equal(mask, plant)
    # walls alone: the threshold falls below MIN_VEGETATION_EXG, nothing to separate
    walls = [SmallFrame(grey=f.grey, exg=rng.normal(-0.1, 0.02, f.exg.shape).astype(np.float32)) for f in frames]
    assert vegetation_masks(walls) is None


def test_select_rear_frames_keeps_the_run_around_the_peak_and_wraps():
    scores = np.full(12, -0.1)
    scores[[5, 6, 7]] = [0.3, 0.4, 0.25]
    scores[2] = 0.35  # a stray side view, not connected to the peak
    assert select_rear_frames(scores, 0.02, 0.5) == (5, 6, 7)
    wrapped = np.roll(scores, 6)  # peak now at 0, run 11, 0, 1
    assert select_rear_frames(wrapped, 0.02, 0.5) == (11, 0, 1)
    assert select_rear_frames(np.full(12, 0.01), 0.02, 0.5) == ()


@pytest.mark.parametrize("n_frames,seed", [(60, 1), (120, 2)])
def test_plain_walls(tmp_path, n_frames, seed):
    paths = render_orbit(tmp_path, n_frames, 320, 180, "plain", seed=seed)
    rear = find_rear_frames(paths, reference=0)
    assert rear.region == "plant" and rear.frames
    assert angle_error_deg(run_centre_deg(rear, n_frames)) <= 15.0
    assert angle_error_deg(circular_centre_deg(list(rear.frames), n_frames)) <= 15.0
    assert rear.scores[0] < 0  # the reference is its own best raw match


def test_textured_walls_of_the_local_renderer(tmp_path):
    paths = render_orbit(tmp_path, 60, 320, 180, "textured", seed=1)
    rear = find_rear_frames(paths, reference=15)
    assert rear.region == "plant"
    assert angle_error_deg(run_centre_deg(rear, 60)) <= 15.0


@pytest.fixture(scope="module")
def generated(tmp_path_factory):
    """Small rice and wheat scenes of the team's generator (textured booth walls)."""
    from ipens_plugin.synth.generate import generate_scene

    root = tmp_path_factory.mktemp("synth")
    scenes = {}
    for species, seed in (("rice", 7), ("wheat", 8)):
        out = root / species
        generate_scene(out, species, seed, 48, 160, 120)
        scenes[species] = out
    return scenes


@pytest.mark.parametrize("species", ["rice", "wheat"])
def test_textured_walls_of_the_generator(generated, species):
    from ipens_plugin.formats.dataset import load_dataset_frames

    data = load_dataset_frames(generated[species])
    n = len(data)
    paths = [data.image_path(i) for i in range(n)]
    for reference in (0, n // 3):
        rear = find_rear_frames(paths, reference=reference, sizes_wh=data.sizes_wh)
        assert rear.region == "plant" and rear.frames, (species, reference)
        assert angle_error_deg(run_centre_deg(rear, n)) <= 15.0, (species, reference, rear.first, rear.last)


def test_cli_json(generated, capsys):
    data = generated["rice"]
    assert rear_main([str(data), "--json"]) == 0
    out = capsys.readouterr().out
    doc = json.loads(out)  # exactly one JSON object on stdout
    assert set(doc) == {"first", "last", "frames", "reference"} and doc["reference"] == 0
    assert doc["frames"] and doc["first"] in doc["frames"] and doc["last"] in doc["frames"]
    n = len(json.loads((data / "transforms.json").read_text())["frames"])
    middle = doc["first"] + ((doc["last"] - doc["first"]) % n) / 2
    assert angle_error_deg(middle * 360 / n) <= 15.0
    assert rear_main([str(data), "--reference", str(n)]) == 2
    assert "reference" in capsys.readouterr().err
    assert rear_main([str(data)]) == 0
    assert f"First rear frame: {doc['first']}" in capsys.readouterr().out


def _prompt(frame: int) -> FramePrompt:
    return FramePrompt(frame_index=frame, points_px=np.array([[5.0, 5.0]], np.float32), point_labels=np.array([1]))


def test_rear_frames_without_prompts_and_message():
    scores = np.zeros(60)
    scores[28:33] = [0.2, 0.3, 0.5, 0.3, 0.2]
    rear = RearFrames(reference=0, frames=(28, 29, 30, 31, 32), first=28, last=32, scores=scores,
                      threshold=0.02, region="plant")
    assert rear.best == 30 and rear.to_json() == {"first": 28, "last": 32, "frames": [28, 29, 30, 31, 32], "reference": 0}
    front_only = PromptSet(targets=(TargetPrompts(1, "leaf", (_prompt(0),)), TargetPrompts(2, "panicle", (_prompt(0),))))
    status = rear_frames_without_prompts(rear, front_only)
    assert status.prompted == () and status.unprompted == (28, 29, 30, 31, 32)
    assert status.targets_without_rear_prompt == (1, 2)
    assert "frame 30" in status.message() and "28-32" in status.message()
    paths = [f"images/frame_{i:05d}.png" for i in range(60)]
    assert "images/frame_00030.png" in status.message(paths)
    partly = PromptSet(targets=(TargetPrompts(1, "leaf", (_prompt(0), _prompt(29))), TargetPrompts(2, "panicle", (_prompt(0),))))
    status = rear_frames_without_prompts(rear, partly)
    assert status.prompted == (29,) and status.targets_without_rear_prompt == (2,)
    assert "Targets 2" in status.message()
    done = PromptSet(targets=(TargetPrompts(1, "leaf", (_prompt(0), _prompt(29))),))
    assert "Every target" in rear_frames_without_prompts(rear, done).message()
    none = RearFrames(reference=0, frames=(), first=None, last=None, scores=np.zeros(60), threshold=0.02, region="plant")
    assert rear_frames_without_prompts(none, done).message().startswith("Rear frames: none")

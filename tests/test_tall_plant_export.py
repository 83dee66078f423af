"""A rice plant whose panicle stands at the top edge of portrait frames, through the real commands: the
masks of 1-2 px grains reach the grid, no prompted target may end empty without saying so, and the mask
grid's box holds every masked organ. At 240x320 px residual handling opens with a 3x3 kernel, which used
to erase every grain and stem."""

import json
import re
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from command_helpers import run_ok
from ipens_plugin.compat import allow_nerfstudio_checkpoints
from ipens_plugin.geometry.frames import dataset_to_training_points
from ipens_plugin.synth import generate_scene
from ipens_plugin.synth.generate import read_surface_ply

pytestmark = pytest.mark.slow




def click_every_organ(scene: Path, key_frames=(0, 8)) -> Path:
    """prompts.json with one positive click per organ that shows on a key frame (the generator's own prompts
    skip organs under 4 px, which are exactly the grains this test is about)."""
    meta = json.loads((scene / "gt" / "instances.json").read_text())
    classes = {o["id"]: o["class"] for o in meta["instances"]}
    clicks = {}
    for frame in key_frames:
        labels = cv2.imread(str(scene / "gt" / "masks" / f"frame_{frame:05d}.png"), cv2.IMREAD_UNCHANGED)
        for tid in np.unique(labels[labels > 0]):
            ys, xs = np.nonzero(labels == tid)
            k = len(xs) // 2
            clicks.setdefault(int(tid), []).append(
                {"frame": frame, "points": [[float(xs[k]), float(ys[k])]], "point_labels": [1]})
    doc = {"version": 1, "targets": [{"id": tid, "label": classes[tid], "prompts": clicks[tid]} for tid in sorted(clicks)]}
    path = scene / "prompts_every_organ.json"
    path.write_text(json.dumps(doc))
    return path


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    root = tmp_path_factory.mktemp("tall")
    scene = generate_scene(root / "scene", "rice", 0, 16, 240, 320, framing="high")
    prompts = click_every_organ(scene)
    run_ok(["ns-train", "ipens-lite", "--data", str(scene), "--max-num-iterations", "300", "--vis", "tensorboard",
          "--pipeline.prompts", str(prompts), "--pipeline.segmenter", "masks",
          "--pipeline.masks-dir", str(scene / "gt" / "masks"), "--pipeline.model.mask-grid-resolution", "64",
          "--pipeline.rear-frame-check", "False", "--output-dir", str(root / "runs")], root)
    config = sorted((root / "runs").glob("*/ipens-lite/*/config.yml"))[-1]
    out = root / "export"
    export = run_ok(["ns-export", "ipens-instances", "--load-config", str(config), "--output-dir", str(out)], root)
    return prompts, scene, config, out, export


def test_no_prompted_target_is_silently_empty(exported):
    prompts, _, _, out, export = exported
    prompted = [t["id"] for t in json.loads(prompts.read_text())["targets"]]
    targets = json.loads((out / "instances.json").read_text())["targets"]
    assert [t["id"] for t in targets] == prompted  # every prompted target is listed, with points or not
    noted = {t["id"]: t["note"] for t in targets if "note" in t}
    for t in targets:
        if t["n_points"] == 0:
            assert noted[t["id"]].startswith("no points: ")
    summary = re.search(r"targets with no points: (\d+), with few points: (\d+)", export.stdout)
    assert summary, export.stdout[-2000:]
    assert int(summary.group(1)) == sum(n.startswith("no points") for n in noted.values())
    assert int(summary.group(1)) + int(summary.group(2)) == len(noted)
    for tid in noted:  # and each is named in a warning as the export runs
        assert re.search(rf"SparseTargetWarning: export: target {tid} \(", export.stderr)


def test_the_masks_of_thin_organs_reach_the_grid(exported):
    """Every prompted grain and stem is lifted into some voxel: residual handling no longer erases organs
    thinner than its kernel (it erased all of them here)."""
    _, _, config, _, _ = exported
    allow_nerfstudio_checkpoints()
    ckpt = sorted((config.parent / "nerfstudio_models").glob("*.ckpt"))[-1]
    state = torch.load(ckpt, map_location="cpu")["pipeline"]
    best = state["_model.mask_grid.scores"].float().amax(dim=(1, 2, 3))
    labels = state["_model.mask_grid._extra_state"]["labels"]
    thin = [k for k, label in enumerate(labels) if label in ("grain", "stem")]
    assert len(thin) >= 3 and any(labels[k] == "grain" for k in thin)
    assert (best[thin] > 0).float().mean() >= 0.8, {labels[k]: float(best[k]) for k in thin}


def test_the_grids_box_holds_every_masked_organ(exported):
    """The lifted grid's box (saved in the checkpoint) contains the true surface of the organs the masks mark,
    the panicle at the top edge included."""
    _, scene, config, _, _ = exported
    allow_nerfstudio_checkpoints()
    ckpt = sorted((config.parent / "nerfstudio_models").glob("*.ckpt"))[-1]
    aabb = torch.load(ckpt, map_location="cpu")["pipeline"]["_model.mask_grid.aabb"].double()
    transform = json.loads((config.parent / "dataparser_transforms.json").read_text())
    points, _, instance = read_surface_ply(scene / "gt" / "surface.ply")
    training = dataset_to_training_points(torch.from_numpy(points[instance > 0].astype(np.float64)),
                                          torch.tensor(transform["transform"], dtype=torch.float64),
                                          float(transform["scale"]))
    inside = ((training >= aabb[0]) & (training <= aabb[1])).all(dim=1)
    assert float(inside.double().mean()) >= 0.99

"""End to end through the real commands: ns-train ipens-lite, lifting, --load-dir, ns-export, ipens-traits."""

import csv
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import open3d as o3d
import pytest
import torch
from scipy.spatial import cKDTree

from command_helpers import run_ok
from ipens_plugin.compat import allow_nerfstudio_checkpoints
from ipens_plugin.method_configs.ipens_methods import LITE_STEPS, ipens_lite_trainer_config
from ipens_plugin.formats.instances import read_labelled_cloud
from ipens_plugin.synth import generate_scene

pytestmark = pytest.mark.slow




def _latestrun_ok(output_dir: Path) -> Path:
    return sorted(output_dir.glob("*/ipens-lite/*/config.yml"))[-1]


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    root = tmp_path_factory.mktemp("e2e")
    scene = generate_scene(root / "scene", "wheat", seed=3, frames=12, width=128, height=96)
    common = [
        "--vis", "tensorboard",
        "--pipeline.prompts", str(scene / "prompts.json"),
        "--pipeline.segmenter", "masks",
        "--pipeline.masks-dir", str(scene / "gt" / "masks"),
        "--pipeline.model.mask-grid-resolution", "32",
        "--pipeline.rear-frame-check", "False",
        "--output-dir", str(root / "runs"),
    ]
    train = run_ok(["ns-train", "ipens-lite", "--data", str(scene), "--max-num-iterations", "300", *common], root)
    first_config = _latestrun_ok(root / "runs")
    return root, scene, common, train, first_config


def _checkpoint(config: Path):
    allow_nerfstudio_checkpoints()
    ckpt = sorted((config.parent / "nerfstudio_models").glob("*.ckpt"))[-1]
    return torch.load(ckpt, map_location="cpu")


def test_training_lifts_and_saves_the_grid(trained):
    _, scene, _, train, config = trained
    assert "lifted" in train.stdout
    state = _checkpoint(config)["pipeline"]
    scores = state["_model.mask_grid.scores"]
    prompts = json.loads((scene / "prompts.json").read_text())
    extra = state["_model.mask_grid._extra_state"]
    assert extra["target_ids"] == [t["id"] for t in prompts["targets"]]
    assert scores.shape == (len(prompts["targets"]), 32, 32, 32)
    assert float(scores.float().max()) > 0


def test_a_short_lite_run_keeps_the_presets_learning_rate_decay(trained):
    """--max-num-iterations 300 is shorter than ipens-lite's 3000: the field's rate after 300 steps is
    that of step 300 of the 3000-step decay, not already the final one."""
    _, _, _, _, config = trained
    optimizers = ipens_lite_trainer_config().optimizers
    schedulers = _checkpoint(config)["schedulers"]
    for group in ("fields", "proposal_networks"):
        lr_init, lr_final = optimizers[group]["optimizer"].lr, optimizers[group]["scheduler"].lr_final
        expected = lr_init * (lr_final / lr_init) ** (300 / LITE_STEPS)
        assert schedulers[group]["_last_lr"][0] == pytest.approx(expected, rel=0.05)


def test_load_dir_only_lifts(trained):
    root, scene, common, _, config = trained
    again = run_ok(
        ["ns-train", "ipens-lite", "--data", str(scene), "--max-num-iterations", "300",
         "--load-dir", str(config.parent / "nerfstudio_models"), "--pipeline.lifting.method", "sgd", *common],
        root,
    )
    assert "lifting only" in again.stdout and "(sgd)" in again.stdout
    newest = _latestrun_ok(root / "runs")
    assert newest != config
    assert [p.name for p in (newest.parent / "nerfstudio_models").glob("*.ckpt")] == ["step-000000299.ckpt"]
    state = _checkpoint(newest)["pipeline"]
    assert float(state["_model.mask_grid.scores"].float().max()) > 0


def test_ns_export_instances_and_traits(trained):
    root, scene, _, _, config = trained
    out = root / "export"
    run_ok(["ns-export", "ipens-instances", "--load-config", str(config), "--output-dir", str(out)], root)
    meta = json.loads((out / "instances.json").read_text())
    assert meta["units"] == "cm"
    cloud = read_labelled_cloud(out / "instances.ply")
    # A 300-step field of a 128x96 scene hardly resolves the 1-px organs, so this checks the
    # plumbing and the frames; lifting accuracy is measured by benchmarks/bench_lifting.py.
    assert len(cloud.points) > 50 and np.isfinite(cloud.score).all()
    assert set(np.unique(cloud.instance)) <= {0, *[t["id"] for t in meta["targets"]]}
    assert sum(t["n_points"] for t in meta["targets"]) == int((cloud.instance > 0).sum())
    read_back = o3d.io.read_point_cloud(str(out / "instances.ply"))
    assert len(read_back.points) == len(cloud.points)
    per_target = sorted((out / "instances").glob("*.ply"))
    assert len(per_target) == len(meta["targets"])
    # back in the dataset frame (cm), not nerfstudio's unit-sized training frame, and cropped to
    # the plant's box (found from the cameras) around the pot at the origin: no booth walls
    # (at +-100 cm) and no floor (z = 0)
    assert np.abs(cloud.points[:, :2]).max() < 60 and cloud.points[:, 2].max() > 15
    assert cloud.points[:, 2].min() > 0.5

    with pytest.raises(AssertionError):
        run_ok(["ns-export", "ipens-instances", "--load-config", str(config), "--output-dir", str(out)], root)

    # depth refinement is on by default, for the points a target can claim; switched off, the points are
    # the field's own rendered ones. (This 300-step field is ~4 cm off, beyond the 3 cm search: how much
    # refinement gains is measured by tests/test_depth_refinement.py and benchmarks/bench_lite_field.py.)
    unrefined = root / "export-unrefined"
    run_ok(["ns-export", "ipens-instances", "--load-config", str(config), "--output-dir", str(unrefined),
          "--refine-depth", "False"], root)
    rendered = read_labelled_cloud(unrefined / "instances.ply").points
    moved = cKDTree(rendered).query(cloud.points)[0]
    assert int((moved > 0.05).sum()) >= 1 and len(rendered) > 50  # few points of this tiny field are claimable
    assert (moved <= 1e-6).mean() > 0.5  # pot and soil no target can claim stay as rendered
    # with --refine-min-gain a point moves only for a clearly better photo match: more stay put
    hesitant = root / "export-min-gain"
    run_ok(["ns-export", "ipens-instances", "--load-config", str(config), "--output-dir", str(hesitant),
          "--refine-min-gain", "0.3"], root)
    moved_hesitant = cKDTree(rendered).query(read_labelled_cloud(hesitant / "instances.ply").points)[0]
    assert (moved_hesitant <= 1e-3).mean() > (moved <= 1e-3).mean()

    traits_out = root / "traits"
    run_ok(["ipens-export", "ipens-traits", "--load-config", str(config), "--output-dir", str(traits_out)], root)
    with open(traits_out / "traits.csv") as handle:
        rows = list(csv.DictReader(handle))
    assert list(rows[0])[:8] == ["id", "label", "n_points", "units", "volume", "area", "length", "width"]
    assert {int(r["id"]) for r in rows} <= {t["id"] for t in meta["targets"]}


_BOX_RENDER_CHECK = """
import json, sys
import numpy as np
from nerfstudio.utils.eval_utils import eval_setup
from ipens_plugin.compat import allow_nerfstudio_checkpoints
from ipens_plugin.method_configs.ipens_methods import LITE_STEPS, ipens_lite_trainer_config
from ipens_plugin.formats.prompts import load_prompts
from ipens_plugin.segmenters.frames import DatasetFrameSource
from ipens_plugin.segmenters.weightfree.segmenter import WeightFreeSegmenter

allow_nerfstudio_checkpoints()
_, pipeline, _, _ = eval_setup(__import__("pathlib").Path(sys.argv[1]), test_mode="inference")
views, box = pipeline.views, pipeline.model.object_aabb
whole, inside = views.render(0), views.render(0, box_training=box)
seen = inside.accumulation > 0.05
source = DatasetFrameSource(sys.argv[2])
prompts = load_prompts(source.dataset.root / "prompts.json", source.dataset.file_paths, source.dataset.sizes_wh)
labels = WeightFreeSegmenter(views).segment(source, prompts)
print(json.dumps({
    "inside_not_above_whole": bool((inside.accumulation <= whole.accumulation + 1e-4).all()),
    "inside_max": float(inside.accumulation.max()),
    "seen_in_box": float(views.in_box(inside.points_dataset[seen], box).mean()),
    "whole_all_in_box": bool(views.in_box(whole.points_dataset[whole.accumulation > 0.5], box).all()),
    "frames": sorted(int(i) for i in labels),
    "shapes_ok": all(labels[i].shape == source.image(i).shape[:2] for i in labels),
    "ids": sorted(int(v) for v in np.unique(np.concatenate([m.ravel() for m in labels.values()]))),
    "prompted": sorted(prompts.ids),
}))
"""


_VIEW_MASKS_CHECK = """
import json, sys
import numpy as np
from nerfstudio.utils.eval_utils import eval_setup
from ipens_plugin.compat import allow_nerfstudio_checkpoints
from ipens_plugin.surface.export import collect_instance_points
from ipens_plugin.surface.view_votes import ViewMasks

allow_nerfstudio_checkpoints()
_, pipeline, _, _ = eval_setup(__import__("pathlib").Path(sys.argv[1]), test_mode="test")
grid = pipeline.model.mask_grid
masks = pipeline.view_masks()
by_views = collect_instance_points(pipeline.views, grid, stride=2, view_masks=masks)
by_grid = collect_instance_points(pipeline.views, grid, stride=2)
first = grid.target_ids[0]
everywhere = ViewMasks({i: np.ones_like(m) for i, m in masks.frame_channels.items()}, masks.lambdas)  # channel 1
by_everywhere = collect_instance_points(pipeline.views, grid, stride=2, view_masks=everywhere)
print(json.dumps({
    "grid_targets": grid.target_ids,
    "frames": sorted(int(i) for i in masks.frame_channels),
    "lambdas": [float(v) for v in masks.lambdas],
    "same_points": bool(np.array_equal(by_views.points, by_grid.points)),
    "first_by_grid": int((by_grid.instance == first).sum()),
    "first_by_everywhere": int((by_everywhere.instance == first).sum()),
}))
"""


def test_export_reads_back_the_lifted_masks_and_votes_with_them(trained):
    """`ns-export` loads the run alone (test mode, no prompts given): the export still finds the masks the grid was
    lifted from (prompts file, mask cache) and labels the same points by the views that see them."""
    _, _, _, _, config = trained
    result = subprocess.run([sys.executable, "-c", _VIEW_MASKS_CHECK, str(config)],
                            capture_output=True, text=True, timeout=900)
    assert result.returncode == 0, result.stderr[-3000:]
    check = json.loads(result.stdout.strip().splitlines()[-1])
    assert check["frames"] == list(range(12))
    assert len(check["lambdas"]) == len(check["grid_targets"]) > 0
    assert check["same_points"]
    # the views' vote is what labels them, not the grid: masks that show the first target on every pixel give it the
    # points its rays reached, which the grid of this 300-step field labels hardly at all (its own masks may agree with
    # the grid everywhere, so they cannot show it)
    assert check["first_by_everywhere"] >= max(10, 2 * check["first_by_grid"]), check


def test_weightfree_segmenter_renders_inside_the_plants_box(trained):
    """The weight-free segmenter on the real trained field (own process, as a user runs it): in-box renders, labels per frame."""
    _, scene, _, _, config = trained
    result = subprocess.run([sys.executable, "-c", _BOX_RENDER_CHECK, str(config), str(scene)],
                            capture_output=True, text=True, timeout=900)
    assert result.returncode == 0, result.stderr[-3000:]
    check = json.loads(result.stdout.strip().splitlines()[-1])
    assert check["inside_not_above_whole"]
    assert check["inside_max"] > 0.5  # the plant and pot are in the box
    assert check["seen_in_box"] > 0.999  # in-box depths lie in the box
    assert not check["whole_all_in_box"]  # the whole ray's depth also lands on walls and floor
    assert check["frames"] == list(range(12)) and check["shapes_ok"]
    # A 300-step 128x96 field hardly resolves the organs, so which targets show is not checked here
    # (benchmarks/bench_segmenters.py measures the quality); only that nothing unprompted does.
    assert set(check["ids"]) - {0} <= set(check["prompted"])


_RENDER_CACHE_CHECK = """
import json, sys
from pathlib import Path
import numpy as np
import torch
from nerfstudio.utils.eval_utils import eval_setup
from ipens_plugin.compat import allow_nerfstudio_checkpoints
from ipens_plugin.surface.refine import DepthRefinement
from ipens_plugin.surface.render_cache import RenderCache
from ipens_plugin.surface.views import FieldViews

allow_nerfstudio_checkpoints()
_, pipeline, _, _ = eval_setup(Path(sys.argv[1]), test_mode="inference")
views, box = pipeline.views, pipeline.model.object_aabb
views.render_cache = RenderCache(Path(sys.argv[2]))
outputs = pipeline.datamanager.train_dataparser_outputs
uncached = FieldViews(pipeline.model, pipeline.data_dir, outputs.dataparser_transform, outputs.dataparser_scale)
segmenting = views.render(1, box_training=box)          # rendered and stored
again = views.render(1, box_training=box)               # read back
exporting = views.render(1, stride=2)                   # every 2nd pixel of the stored stride-1 render
hits_before_change = views.render_cache.hits
fresh, fresh_whole = uncached.render(1, box_training=box), uncached.render(1)
with torch.no_grad():
    pipeline.model.field.mlp_head[2].bias += 1.0        # another field: its renders are not the old ones
changed = views.render(1, box_training=box)
hits_after_change = views.render_cache.hits
# refinement: half of frame 1's opaque pixels, then all of them; only the second half is refined the second time
refinement = DepthRefinement.in_cm(1.0)
surfaces = [views.render(i, stride=2) for i in range(len(views))]
occluders = [s.occluder_z_depth() for s in surfaces]
opaque = (surfaces[1].accumulation >= 0.9) & np.isfinite(surfaces[1].points_dataset).all(axis=-1)
pixels = np.flatnonzero(opaque)
points = surfaces[1].points_dataset.reshape(-1, 3)[pixels].astype(np.float64)
def request(views, chosen):
    per_frame = [np.zeros(0, np.int64)] * len(surfaces)
    per_frame[1] = chosen
    at = np.searchsorted(pixels, chosen)
    points_per_frame = [np.zeros((0, 3))] * len(surfaces)
    points_per_frame[1] = points[at]
    return views.refine_points(points_per_frame, per_frame, occluders, 2, refinement)[1]
half = request(views, pixels[::2])
reused_after_half = views.refined_reused
full = request(views, pixels)
reference = request(uncached, pixels)
print(json.dumps({
    "hits_before_change": hits_before_change,
    "hits_after_change": hits_after_change,
    "again_same": bool(np.array_equal(again.points_dataset, segmenting.points_dataset)
                       and np.array_equal(again.rgb, segmenting.rgb)),
    "render_deterministic": bool(np.array_equal(fresh.rgb, segmenting.rgb)
                                 and np.allclose(fresh.z_depth, segmenting.z_depth, equal_nan=True)),
    "export_is_every_2nd": bool(np.allclose(exporting.points_dataset, fresh_whole.points_dataset[::2, ::2], equal_nan=True)
                                and np.array_equal(exporting.accumulation, fresh_whole.accumulation[::2, ::2])),
    "export_stride": exporting.stride,
    "changed_field_rerendered": bool(not np.array_equal(changed.rgb, segmenting.rgb)),
    "fields_cached": len([p for p in Path(sys.argv[2]).iterdir() if p.is_dir()]),
    "refined_points": len(pixels),
    "moved_share": float(np.mean(np.linalg.norm(reference - points, axis=1) > 1e-6)),
    "reused_after_half": reused_after_half,
    "reused_after_full": views.refined_reused,
    "half_read_back": bool(np.array_equal(full[::2], half)),
    "full_as_uncached": float(np.abs(full - reference).max()),
}))
"""


def test_render_cache_serves_the_export_from_the_segmenters_renders(trained, tmp_path):
    """A frame the weight-free segmenter rendered is read back, not rendered again, by the export (stride 2, no box)
    of the same field; a changed field renders anew. Refined points are read back by pixel: a second request refines
    only the pixels the first did not, and gets what an uncached refinement gives."""
    _, _, _, _, config = trained
    result = subprocess.run([sys.executable, "-c", _RENDER_CACHE_CHECK, str(config), str(tmp_path / "renders")],
                            capture_output=True, text=True, timeout=900)
    assert result.returncode == 0, result.stderr[-3000:]
    check = json.loads(result.stdout.strip().splitlines()[-1])
    assert check["hits_before_change"] == 2
    assert check["hits_after_change"] == 2
    assert check["again_same"] and check["render_deterministic"]
    assert check["export_is_every_2nd"] and check["export_stride"] == 2
    assert check["changed_field_rerendered"] and check["fields_cached"] == 2
    # refined points: the second request refines only the pixels the first did not, and reads the others back
    assert check["refined_points"] > 100 and check["moved_share"] > 0.1  # the refinement moved points: not a no-op
    assert check["reused_after_half"] == 0
    assert check["reused_after_full"] == (check["refined_points"] + 1) // 2
    assert check["half_read_back"] and check["full_as_uncached"] < 1e-5

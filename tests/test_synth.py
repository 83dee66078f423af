"""ipens-synth: real small scenes, checked against the contracts and against their own geometry."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from ipens_plugin.formats.dataset import load_dataset_frames
from ipens_plugin.formats.prompts import load_prompts
from ipens_plugin.synth import generate_scene, organs
from ipens_plugin.synth.cli import main
from ipens_plugin.synth.generate import SynthError, build_scene, read_surface_ply
from ipens_plugin.synth.plant import build_plant

FRAMES, W, H = 12, 128, 96


@pytest.fixture(scope="module")
def rice_scene(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return generate_scene(tmp_path_factory.mktemp("synth") / "rice", "rice", 3, FRAMES, W, H)


def _files(root: Path) -> dict:
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_deterministic_for_a_seed(rice_scene: Path, tmp_path: Path) -> None:
    again = generate_scene(tmp_path / "again", "rice", 3, FRAMES, W, H)
    first, second = _files(rice_scene), _files(again)
    assert first.keys() == second.keys()
    assert all(first[k] == second[k] for k in first), [k for k in first if first[k] != second[k]]
    assert build_plant("rice", np.random.default_rng(3)).instances() != \
        build_plant("rice", np.random.default_rng(4)).instances()


def test_files_follow_the_contracts(rice_scene: Path) -> None:
    frames = load_dataset_frames(rice_scene)
    assert len(frames) == FRAMES and frames.units == "cm"
    assert frames.sizes_wh == [(W, H)] * FRAMES
    meta = json.loads((rice_scene / "transforms.json").read_text())
    assert meta["camera_model"] in ("OPENCV", "PINHOLE")
    assert frames.file_paths[0] == "images/frame_00000.png"
    np.testing.assert_allclose(frames.c2w[:, 3], np.tile([0.0, 0.0, 0.0, 1.0], (FRAMES, 1)))
    np.testing.assert_allclose(np.linalg.det(frames.c2w[:, :3, :3]), 1.0, atol=1e-6)
    truth = json.loads((rice_scene / "gt" / "instances.json").read_text())
    assert truth["units"] == "cm"
    ids = {i["id"] for i in truth["instances"]}
    assert all(isinstance(i, int) and i > 0 for i in ids)
    assert {i["class"] for i in truth["instances"]} == {"grain", "leaf", "stem"}
    seen = set()
    for path in frames.file_paths:
        image = cv2.imread(str(rice_scene / path), cv2.IMREAD_UNCHANGED)
        assert image.shape == (H, W, 3) and image.dtype == np.uint8
        mask = cv2.imread(str(rice_scene / "gt" / "masks" / (Path(path).stem + ".png")), cv2.IMREAD_UNCHANGED)
        assert mask.dtype == np.uint16 and mask.shape == (H, W)
        values = set(np.unique(mask).tolist()) - {0}
        assert values <= ids
        seen |= values
    assert len(seen) > 0.5 * len(ids)
    prompts = load_prompts(rice_scene / "prompts.json", frames.file_paths, frames.sizes_wh)
    assert prompts.key_frames() == [0, FRAMES // 2]
    assert set(prompts.ids) <= ids
    assert {prompts.labels[i] for i in prompts.ids} >= {"leaf", "stem"}
    for frame in prompts.key_frames():
        mask = cv2.imread(str(rice_scene / "gt" / "masks" / f"frame_{frame:05d}.png"), cv2.IMREAD_UNCHANGED)
        for target, prompt in prompts.on_frame(frame):
            assert list(prompt.point_labels) == [1, 1, 0, 0]
            x, y = prompt.points_px.astype(int).T
            assert (mask[y[:2], x[:2]] == target.id).all()
            assert (mask[y[2:], x[2:]] != target.id).all()
            assert np.hypot(*(prompt.points_px[2:] - prompt.points_px[:2].mean(0)).T).min() < 0.5 * max(W, H)
    pts, rgb, inst = read_surface_ply(rice_scene / "gt" / "surface.ply")
    assert len(pts) >= 150_000 and rgb.dtype == np.uint8
    counts = np.bincount(inst, minlength=max(ids) + 1)
    assert (counts[sorted(ids)] >= 60).all()


def test_gt_surface_projects_onto_its_masks(tmp_path: Path) -> None:
    """Project surface samples with the written cameras: unoccluded ones land on their own mask.

    Run at 320x240 so leaves and stems span pixels; catches any camera-convention bug
    (flipped axis, c2w vs w2c, wrong focal length or principal point).
    """
    import open3d as o3d
    from scipy import ndimage

    w, h = 320, 240
    root = generate_scene(tmp_path / "wide", "rice", 3, 4, w, h)
    frames = load_dataset_frames(root)
    _, renderer, _, _ = build_scene("rice", 3, 4, w, h)
    pts, _, inst = read_surface_ply(root / "gt" / "surface.ply")
    keep = inst > 0
    pts, inst = pts[keep].astype(np.float64), inst[keep]
    medians, p90s = [], []
    for k in range(len(frames)):
        c2w = frames.c2w[k]
        fx, fy, cx, cy = frames.intrinsics[k]
        cam = (pts - c2w[:3, 3]) @ c2w[:3, :3]  # world -> camera (OpenGL: -z forward, y up)
        u = fx * cam[:, 0] / -cam[:, 2] + cx
        v = -fy * cam[:, 1] / -cam[:, 2] + cy
        inside = (cam[:, 2] < 0) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
        ray = pts[inside] - c2w[:3, 3]
        dist = np.linalg.norm(ray, axis=1)
        rays = np.concatenate([np.broadcast_to(c2w[:3, 3], ray.shape), ray / dist[:, None]], 1).astype(np.float32)
        t_hit = renderer.scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
        visible = t_hit > dist - 0.05
        mask = cv2.imread(str(root / "gt" / "masks" / f"frame_{k:05d}.png"), cv2.IMREAD_UNCHANGED)
        col, row = u[inside][visible].astype(int), v[inside][visible].astype(int)
        ids = inst[inside][visible]
        for tid in np.unique(ids):
            if (mask == tid).sum() < 30:
                continue
            off_mask_px = ndimage.distance_transform_edt(mask != tid)[row[ids == tid], col[ids == tid]]
            medians.append(np.median(off_mask_px))
            p90s.append(np.percentile(off_mask_px, 90))
    assert len(medians) >= 20
    assert np.mean(np.asarray(medians) == 0) > 0.9, medians
    assert np.mean(np.asarray(p90s) <= 2.0) > 0.75, p90s


def test_rice_grain_counts_and_plant_size() -> None:
    for seed in range(6):
        for species in ("rice", "wheat"):
            plant = build_plant(species, np.random.default_rng(seed))
            labels = [o.label for o in plant.organs]
            assert 32 <= plant.height_cm <= 62, (species, seed, plant.height_cm)
            assert [o.instance_id for o in plant.organs] == list(range(1, len(labels) + 1))
            if species == "rice":
                assert 30 <= labels.count("grain") <= 60
                assert "panicle" not in labels
            else:
                assert labels.count("panicle") == labels.count("stem") >= 3
                assert "grain" not in labels


def test_truth_traits_are_plausible() -> None:
    for species in ("rice", "wheat"):
        plant = build_plant(species, np.random.default_rng(11))
        for organ in plant.organs:
            t = organ.mesh.traits
            assert all(v > 0 for v in t.values())
            if organ.label == "leaf":
                assert 10 < t["length"] < 40 and 0.4 < t["width"] < 1.5
                assert 0.4 * t["length"] * t["width"] < t["area"] < t["length"] * t["width"]
            elif organ.label == "grain":
                assert 0.012 < t["volume"] < 0.035
            elif organ.label == "panicle":
                assert 1.0 < t["volume"] < 12.0
            else:
                assert 15 < t["length"] < 75


def test_organ_api_truth_matches_meshes() -> None:
    import trimesh

    rng = np.random.default_rng(0)
    grain = organs.make_grain(rng)
    mesh = trimesh.Trimesh(grain.vertices, grain.faces)
    assert mesh.is_watertight and mesh.volume == pytest.approx(grain.traits["volume"], rel=1e-6)
    spike = organs.make_spike(rng)
    mesh = trimesh.Trimesh(spike.vertices, spike.faces)
    assert mesh.is_watertight and mesh.volume == pytest.approx(spike.traits["volume"], rel=1e-6)
    leaf = organs.make_leaf(rng, "wheat", length=20.0, width=0.7, droop_deg=0.0)
    assert leaf.traits["length"] == pytest.approx(20.0, rel=0.01)
    assert leaf.traits["width"] == pytest.approx(0.7, rel=0.01)
    stem = organs.make_stem(rng, "rice", length=40.0)
    assert stem.traits["length"] == pytest.approx(40.0, rel=0.01)
    pts, inst, _ = organs.sample_surface([leaf.vertices, grain.vertices], [leaf.faces, grain.faces], [5, 9], rng,
                                         n_points=2000, min_points=80)
    assert set(np.unique(inst)) == {5, 9} and (inst == 9).sum() >= 80
    # points lie on the leaf: within the blade's bounding box
    lo, hi = leaf.vertices.min(0) - 1e-6, leaf.vertices.max(0) + 1e-6
    assert ((pts[inst == 5] >= lo) & (pts[inst == 5] <= hi)).all()


def test_cli_refuses_non_empty_output(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / "scene"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    argv = [str(out), "--species", "wheat", "--seed", "1", "--frames", "4", "--width", "32", "--height", "24"]
    assert main(argv) == 2
    assert "not empty" in capsys.readouterr().err
    assert (out / "keep.txt").read_text() == "mine"
    assert main([*argv, "--overwrite"]) == 0
    assert not (out / "keep.txt").exists() and (out / "transforms.json").is_file()
    assert [p.name for p in tmp_path.iterdir()] == ["scene"]
    with pytest.raises(SynthError, match="species"):
        generate_scene(tmp_path / "maize", "maize", 0, 4, 32, 24)
    assert [p.name for p in tmp_path.iterdir()] == ["scene"]


def test_texture_lookup_is_bilinear_for_many_points() -> None:
    """A full-size frame looks up far more than 32767 texels at once (cv2.remap's row limit)."""
    from ipens_plugin.synth import noise

    rng = np.random.default_rng(0)
    image = rng.random((64, 48, 3)).astype(np.float32)
    uv = rng.random((70_001, 2))
    got = noise.sample_bilinear(image, uv)
    x, y = uv[:, 0] * 47, uv[:, 1] * 63
    x0, y0 = np.minimum(x.astype(int), 46), np.minimum(y.astype(int), 62)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    want = (image[y0, x0] * (1 - fx) + image[y0, x0 + 1] * fx) * (1 - fy) + \
        (image[y0 + 1, x0] * (1 - fx) + image[y0 + 1, x0 + 1] * fx) * fy
    assert got.shape == (70_001, 3)
    assert np.abs(got - want).max() < 1.0 / 16


def test_high_framing_puts_the_panicle_at_the_top_edge() -> None:
    """--framing high: the grains stand in the top tenth of every frame and the plant's top leaves a few
    views, by at most 3 % of the height; centred framing keeps the whole plant inside every frame."""
    from ipens_plugin.synth.scene import project

    w, h = 150, 200
    for framing in ("high", "centred"):
        plant, _, camera, poses = build_scene("rice", 0, 24, w, h, framing)
        grains = np.concatenate([o.geometry()[0] for o in plant.organs if o.label == "grain"])
        grain_top = np.array([project(grains, pose, camera)[0][:, 1].min() for pose in poses])
        plant_top = np.array([project(plant.plant_vertices(), pose, camera)[0][:, 1].min() for pose in poses])
        if framing == "high":
            assert grain_top.max() < 0.1 * h
            assert (plant_top < 0).any() and plant_top.min() >= -0.03 * h
        else:
            assert grain_top.min() > 0.2 * h and (plant_top > 0).all()

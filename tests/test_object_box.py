"""The plant's box from cameras alone: a ring of cameras that keeps an object in frame."""

import numpy as np
import torch

from ipens_plugin.geometry.boxes import box_holding_targets, common_view_box
from ipens_plugin.synth.scene import Camera, look_at, project

SEARCH = torch.tensor([[-10.0, -10.0, -10.0], [10.0, 10.0, 10.0]])


def _ring(n: int, radius: float, height: float, target=(0.0, 0.0, 0.0)) -> torch.Tensor:
    """Cameras on a circle of `radius` at `height` above `target`, all looking at it."""
    centre = np.asarray(target, dtype=np.float64)
    angles = np.linspace(0, 2 * np.pi, n, endpoint=False)
    poses = [look_at(centre + [radius * np.cos(a), radius * np.sin(a), height], centre) for a in angles]
    return torch.from_numpy(np.stack(poses)[:, :3]).float()


def _intrinsics(n: int, focal_px: float, width: int, height: int):
    intrinsics = torch.tensor([[focal_px, focal_px, width / 2, height / 2]]).repeat(n, 1)
    return intrinsics, torch.tensor([[width, height]]).repeat(n, 1)


def test_box_is_around_what_every_camera_sees():
    c2w = _ring(24, radius=5.0, height=2.0)
    intrinsics, sizes = _intrinsics(24, focal_px=200.0, width=200, height=150)
    box = common_view_box(c2w, intrinsics, sizes, SEARCH)
    assert torch.all(box[0] < 0) and torch.all(box[1] > 0)  # the orbit's centre is inside
    extent = box[1] - box[0]
    assert torch.all(extent < 0.5 * (SEARCH[1] - SEARCH[0]))  # much tighter than the search box
    # A camera at distance ~5.4 with a half field of view of atan(100/200) sees +-2.4 across at the centre;
    # the region all of them share is no wider than that.
    assert float(extent[:2].max()) < 2 * 2.7
    # Points well inside the box are in (nearly) every image, by the synthetic renderer's own projection.
    centre = box.mean(dim=0)
    inner = torch.cat([centre[None], centre + 0.25 * torch.diag(extent), centre - 0.25 * torch.diag(extent)])
    inner = inner.numpy().astype(np.float64)
    assert _fraction_seeing(inner, c2w, 200.0, 200, 150) >= 0.9


def test_box_follows_an_off_centre_object():
    c2w = _ring(24, radius=5.0, height=2.0, target=(3.0, -2.0, 1.0))
    intrinsics, sizes = _intrinsics(24, focal_px=200.0, width=200, height=150)
    box = common_view_box(c2w, intrinsics, sizes, SEARCH)
    centre = box.mean(dim=0)
    assert torch.allclose(centre, torch.tensor([3.0, -2.0, 1.0]), atol=0.8)


def test_cameras_without_a_shared_view_give_the_search_box():
    c2w = _ring(8, radius=5.0, height=0.0)
    c2w[:, :, :3] = -c2w[:, :, :3]  # every camera looks away from the centre
    intrinsics, sizes = _intrinsics(8, focal_px=200.0, width=200, height=150)
    assert torch.equal(common_view_box(c2w, intrinsics, sizes, SEARCH), SEARCH)


def _fraction_seeing(points: np.ndarray, c2w: torch.Tensor, focal_px: float, width: int, height: int) -> float:
    """Smallest fraction of cameras that see any of `points` [P, 3]."""
    camera = Camera(width, height, focal_px, focal_px, width / 2, height / 2)
    seen = np.zeros(len(points))
    for pose in c2w.double().numpy():
        uv, depth = project(points, np.vstack([pose, [0, 0, 0, 1]]), camera)
        seen += (depth > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < width) & (uv[:, 1] >= 0) & (uv[:, 1] < height)
    return float(seen.min() / len(c2w))


BOX = np.array([[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]])
LIMIT = np.array([[-5.0, -5.0, -5.0], [5.0, 5.0, 5.0]])


def _blob(centre, n=400, spread=0.1, seed=0) -> np.ndarray:
    return np.random.default_rng(seed).normal(centre, spread, size=(n, 3))


def test_box_grows_to_hold_a_target_whose_masks_lie_above_it():
    """A panicle above the top of the cameras' box: the box grows to hold it, and says it was outside."""
    leaf, panicle = _blob([0.0, 0.0, 0.0]), _blob([0.2, 0.0, 1.6], seed=1)
    box, outside = box_holding_targets(BOX, [leaf, panicle], LIMIT, margin=0.05)
    assert outside[0] == 0.0 and outside[1] == 1.0
    assert np.array_equal(box[0], BOX[0])  # nothing pulls the bottom or the sides beyond the panicle
    assert 1.6 < box[1, 2] < 2.0
    inside = ((panicle >= box[0]) & (panicle <= box[1])).all(axis=1).mean()
    assert inside >= 0.9


def test_a_few_mask_edge_rays_on_the_floor_do_not_move_the_box():
    """5 % of a stem's masked rays end on the floor far below: under min_outside, so the box stays."""
    stem = np.concatenate([_blob([0.0, 0.0, 0.0], n=380), _blob([0.0, 0.0, -4.0], n=20, seed=2)])
    box, outside = box_holding_targets(BOX, [stem], LIMIT)
    assert np.array_equal(box, BOX) and abs(outside[0] - 0.05) < 1e-9


def test_growth_stops_at_the_limit_and_a_fixed_box_only_reports():
    far = _blob([0.0, 0.0, 7.0], spread=0.5)
    box, _ = box_holding_targets(BOX, [far], LIMIT)
    assert box[1, 2] == LIMIT[1, 2]
    fixed, outside = box_holding_targets(BOX, [far, np.zeros((0, 3))], BOX)
    assert np.array_equal(fixed, BOX) and outside == [1.0, 0.0]

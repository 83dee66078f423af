"""Mask grid lookups and both liftings on a small analytic scene (no radiance field needed)."""

import numpy as np
import pytest
import torch

from ipens_plugin.lifting.lift import (
    RayChunk,
    VoteAccumulator,
    assign_instances,
    lift_sgd,
    projection_loss,
    render_masks,
)
from ipens_plugin.lifting.grid import MaskGrid, query_grid, trilinear_corners
from ipens_plugin.lifting.ray_selection import lifting_ray_weights
from ipens_plugin.pipeline import rays_through_box

AABB = torch.tensor([[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]])


def test_trilinear_corners_match_grid_sample_lookup():
    torch.manual_seed(0)
    resolution = 9
    values = torch.rand(1, resolution, resolution, resolution)
    points = torch.rand(500, 3) * 1.8 - 0.9
    indices, weights = trilinear_corners(points, AABB, resolution)
    assert torch.allclose(weights.sum(dim=-1), torch.ones(500), atol=1e-5)
    by_scatter = (values.reshape(-1)[indices] * weights).sum(dim=-1)
    by_grid_sample = query_grid(values, AABB, points)[:, 0]
    assert torch.allclose(by_scatter, by_grid_sample, atol=1e-5)


def test_points_outside_the_box_have_no_weight():
    _, weights = trilinear_corners(torch.tensor([[1.5, 0.0, 0.0], [0.0, -2.0, 0.0]]), AABB, 8)
    assert torch.all(weights == 0)


BOXES = [(np.array([-0.6, -0.2, -0.2]), np.array([-0.1, 0.3, 0.3])), (np.array([0.1, -0.3, -0.3]), np.array([0.5, 0.1, 0.1]))]
"""Targets 1 and 2 of the analytic scene; rays that miss both end on a floor (label 0)."""


def _rays_to_boxes(origin: np.ndarray, directions: np.ndarray, t: np.ndarray, floor_z: float = -np.inf) -> RayChunk:
    """Rays from `origin` along unit `directions` [R, 3], sampled at `t`: all weight on the first box hit, or
    on the plane z = `floor_z` (label 0), or on the last sample."""
    positions = origin + directions[:, None, :] * t[None, :, None]
    n_rays = len(directions)
    labels = np.zeros(n_rays, dtype=np.int64)
    weights = np.zeros((n_rays, len(t)))
    below = positions[..., 2] <= floor_z
    hit_t = np.where(below.any(axis=1), t[below.argmax(axis=1)], np.inf)
    for k, (lo, hi) in enumerate(BOXES, start=1):
        inside = ((positions >= lo) & (positions <= hi)).all(axis=-1)
        first = np.where(inside.any(axis=1), inside.argmax(axis=1), -1)
        closer = (first >= 0) & (t[first] < hit_t)
        hit_t[closer] = t[first[closer]]
        labels[closer] = k
    hit_t[~np.isfinite(hit_t)] = t[-1]
    idx = np.abs(t[None, :] - hit_t[:, None]).argmin(axis=1)
    weights[np.arange(n_rays), idx] = 1.0
    return RayChunk(positions=torch.from_numpy(positions).float(), weights=torch.from_numpy(weights).float(),
                    labels=torch.from_numpy(labels))


def _scene_chunks(n_views: int = 12, rays_per_view: int = 600, seed: int = 0):
    """Rays from cameras on a circle to random points, hitting the first of the two boxes or the floor."""
    rng = np.random.default_rng(seed)
    chunks = []
    t = np.linspace(0.05, 4.0, 96)
    for view in range(n_views):
        angle = 2 * np.pi * view / n_views
        origin = np.array([2.5 * np.cos(angle), 2.5 * np.sin(angle), 0.4])
        directions = rng.uniform(-0.7, 0.7, size=(rays_per_view, 3)) - origin
        chunks.append(_rays_to_boxes(origin, directions / np.linalg.norm(directions, axis=1, keepdims=True), t))
    return chunks


def test_linear_and_sgd_lifting_give_the_same_segmentation():
    chunks = _scene_chunks()
    resolution, lam = 24, 1.0
    accumulator = VoteAccumulator(2, resolution, AABB)
    for chunk in chunks:
        accumulator.add(chunk)
    linear = accumulator.scores(lam)
    sgd = lift_sgd(chunks, 2, resolution, AABB, lam, lr=0.1)
    seen = accumulator.support.view(resolution, resolution, resolution) > 1e-6
    linear_instance, _ = assign_instances(linear.permute(1, 2, 3, 0)[seen])
    sgd_instance, _ = assign_instances(sgd.permute(1, 2, 3, 0)[seen])
    assert (linear_instance > 0).sum() > 20
    assert torch.equal(linear_instance, sgd_instance)


def test_per_target_lambda_scores_each_channel_with_its_own_lambda():
    """Per-class lambdas: channel i of the scores is what lifting with lambda_i alone gives, in both ways."""
    chunks = _scene_chunks()
    resolution = 16
    accumulator = VoteAccumulator(2, resolution, AABB)
    for chunk in chunks:
        accumulator.add(chunk)
    per_target = accumulator.scores(torch.tensor([0.05, 1.0]))
    assert torch.allclose(per_target[0], accumulator.scores(0.05)[0])
    assert torch.allclose(per_target[1], accumulator.scores(1.0)[1])
    assert not torch.allclose(per_target[0], accumulator.scores(1.0)[0])
    sgd = lift_sgd(chunks, 2, resolution, AABB, torch.tensor([0.05, 1.0]), lr=0.1)
    seen = accumulator.support.view(resolution, resolution, resolution) > 1e-6
    linear_instance, _ = assign_instances(per_target.permute(1, 2, 3, 0)[seen])
    sgd_instance, _ = assign_instances(sgd.permute(1, 2, 3, 0)[seen])
    assert torch.equal(linear_instance, sgd_instance)


def test_lifted_grid_reproduces_the_2d_labels():
    chunks = _scene_chunks(seed=1)
    accumulator = VoteAccumulator(2, 32, AABB)
    for chunk in chunks:
        accumulator.add(chunk)
    scores = accumulator.scores(1.0)
    held_out = _scene_chunks(n_views=5, seed=7)
    correct = total = 0
    for chunk in held_out:
        rendered = render_masks(scores, AABB, chunk.positions, chunk.weights)
        predicted, _ = assign_instances(rendered)
        correct += int((predicted == chunk.labels).sum())
        total += len(chunk.labels)
    assert correct / total > 0.9


def test_votes_of_no_information_rays_are_ignored():
    chunk = _scene_chunks(n_views=1)[0]
    silent = RayChunk(chunk.positions, chunk.weights, torch.full_like(chunk.labels, -1))
    accumulator = VoteAccumulator(2, 16, AABB)
    accumulator.add(silent)
    assert accumulator.support.sum() == 0 and accumulator.votes.sum() == 0


def test_projection_loss_is_the_papers_formula():
    rendered = torch.tensor([[0.8, 0.1], [0.2, 0.6], [0.3, 0.3]])
    labels = torch.tensor([1, 2, 0])
    lam = 0.5
    expected = -(0.8 + 0.6) + lam * (0.1 + 0.2 + 0.3 + 0.3)
    assert torch.isclose(projection_loss(rendered, labels, lam), torch.tensor(expected))


def test_many_targets_cost_no_more_memory_per_ray():
    chunk = _scene_chunks(n_views=1)[0]
    labels = torch.randint(0, 65, chunk.labels.shape)
    accumulator = VoteAccumulator(64, 32, AABB)
    accumulator.add(RayChunk(chunk.positions, chunk.weights, labels))
    assert accumulator.votes.numel() == 64 * 32**3
    _, corner_weights = trilinear_corners(chunk.positions.reshape(-1, 3), AABB, 32)
    inside_weight = (corner_weights.sum(dim=-1).view(chunk.weights.shape) * chunk.weights)[labels > 0].sum()
    assert inside_weight > 0
    assert torch.isclose(accumulator.votes.sum(), inside_weight, rtol=1e-4)


def test_mask_grid_state_round_trip_resizes():
    grid = MaskGrid(8, AABB)
    grid.set_scores(torch.rand(3, 8, 8, 8), AABB, [4, 7, 9], ["leaf", "stem", "grain"])
    fresh = MaskGrid(16, AABB)
    fresh.load_state_dict(grid.state_dict())
    assert fresh.target_ids == [4, 7, 9] and fresh.labels == ["leaf", "stem", "grain"]
    assert torch.equal(fresh.scores, grid.scores) and fresh.resolution == 8


def test_rays_that_miss_the_box_are_found():
    origins = torch.tensor([[-3.0, 0.0, 0.0], [-3.0, 0.0, 0.0], [-3.0, 2.0, 0.0], [0.0, 0.0, 0.0], [3.0, 0.0, 0.0]])
    directions = torch.tensor([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])
    # through; parallel beside it; parallel above it; starting inside; pointing away from it
    assert rays_through_box(origins, directions, AABB).tolist() == [True, False, False, True, False]
    # a ray that misses the box adds nothing: its trilinear weights are all 0
    t = torch.linspace(0, 6, 50)[:, None]
    _, weights = trilinear_corners(origins[2] + t * directions[2], AABB, 8)
    assert torch.all(weights == 0)


def test_claimable_covers_every_point_a_move_within_reach_could_assign():
    """A point that `claimable` rejects scores at most the threshold for every target wherever it moves
    within the reach; a point that scores above it is claimable."""
    generator = torch.Generator().manual_seed(4)
    resolution = 16
    scores = torch.full((2, resolution, resolution, resolution), -1.0)
    scores[0, 3:5, 4:6, 10:12] = 2.0
    scores[1, 12, 12, 2] = 1.0
    aabb = torch.tensor([[0.0, 0.0, 0.0], [1.5, 1.5, 1.5]])
    grid = MaskGrid(resolution, aabb)
    grid.set_scores(scores, aabb, [7, 9], ["leaf", "grain"], [0, 0])
    reach = 0.15
    points = torch.rand(4000, 3, generator=generator) * 1.5
    claimable = grid.claimable(points, reach)
    assert 0 < int(claimable.sum()) < len(points)
    for _ in range(20):
        moved = points + (torch.rand(4000, 3, generator=generator) * 2 - 1) * reach
        best = grid.query(moved).float().amax(dim=-1)
        assert not bool(((best > 0) & ~claimable).any())
    assert bool(claimable[grid.query(points).float().amax(dim=-1) > 0].all())


def test_far_rays_are_subsampled_without_bias():
    """Target pixels and their 2-px ring weigh 1, one far pixel in 2x2 weighs 4, no-information pixels 0; over
    four consecutive frames every informative pixel weighs 1 on average, so the support B is unbiased."""
    labels = torch.zeros(30, 40, dtype=torch.long)
    labels[10:13, 20:22] = 3
    labels[:, 35:] = -1
    frames = [lifting_ray_weights(labels, k, near_px=2, stride=2) for k in range(4)]
    near = torch.zeros(30, 40, dtype=torch.bool)
    near[8:15, 18:24] = True
    for weight in frames:
        assert torch.all(weight[near] == 1) and torch.all(weight[:, 35:] == 0)
        far = weight[~near & (labels >= 0)]
        assert set(far.unique().tolist()) == {0.0, 4.0}
        assert (far == 4).float().mean() == pytest.approx(0.25, abs=0.02)
    assert torch.equal(torch.stack(frames).mean(dim=0), (labels >= 0).float())
    assert torch.equal(lifting_ray_weights(labels, 5, near_px=2, stride=1), (labels >= 0).float())


def _image_chunks(n_views: int, size: int = 64):
    """Every pixel's ray of `size` x `size` pinhole views on a circle, looking down at the two boxes on a floor;
    every third view's mask misses target 2 (its pixels say 0), which only the lambda penalty answers."""
    t = np.linspace(0.05, 4.0, 96)
    chunks = []
    for view in range(n_views):
        angle = 2 * np.pi * view / n_views
        origin = np.array([2.5 * np.cos(angle), 2.5 * np.sin(angle), 1.2])
        forward = -origin / np.linalg.norm(origin)
        right = np.cross(forward, [0.0, 0.0, 1.0])
        right /= np.linalg.norm(right)
        up = np.cross(right, forward)
        v, u = np.meshgrid(np.linspace(-0.45, 0.45, size), np.linspace(-0.45, 0.45, size), indexing="ij")
        directions = forward + u.reshape(-1, 1) * right - v.reshape(-1, 1) * up
        chunk = _rays_to_boxes(origin, directions / np.linalg.norm(directions, axis=1, keepdims=True), t, floor_z=-0.3)
        if view % 3 == 0:
            chunk.labels[chunk.labels == 2] = 0
        chunks.append(chunk)
    return chunks


def test_subsampled_far_rays_lift_what_every_ray_lifts():
    """Rendering every ray near the targets' masks and one in four of the rest, from about a third of the rays:
    the targets' votes are the same, the support B of the seen voxels stays unbiased (weighing the far rays 1
    instead of 4 would read it 47 % low) and within 10 % voxel by voxel, and the voxels get the same labels."""
    size, resolution, lam = 64, 24, 0.3
    full, sparse = VoteAccumulator(2, resolution, AABB), VoteAccumulator(2, resolution, AABB)
    rendered = total = 0
    for view, chunk in enumerate(_image_chunks(24, size)):
        full.add(chunk)
        weight = lifting_ray_weights(chunk.labels.view(size, size), view, near_px=2, stride=2).reshape(-1)
        keep = weight > 0
        sparse.add(RayChunk(chunk.positions[keep], chunk.weights[keep] * weight[keep, None], chunk.labels[keep]))
        rendered, total = rendered + int(keep.sum()), total + len(keep)
    assert rendered < 0.4 * total
    assert torch.equal(sparse.votes, full.votes)
    seen = full.support > 1.0
    assert sparse.support[seen].sum() / full.support[seen].sum() == pytest.approx(1.0, abs=0.02)
    assert (sparse.support[seen] - full.support[seen]).abs().sum() / full.support[seen].sum() < 0.1
    seen = seen.view(resolution, resolution, resolution)
    by_full, _ = assign_instances(full.scores(lam).permute(1, 2, 3, 0)[seen])
    by_sparse, _ = assign_instances(sparse.scores(lam).permute(1, 2, 3, 0)[seen])
    assert (by_full > 0).sum() > 300
    assert (by_full == by_sparse).float().mean() > 0.99

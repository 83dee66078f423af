"""The in-box median depth: a faint organ in front of a wall gets its own depth, not the wall's."""

from __future__ import annotations

import torch

from ipens_plugin.surface.box_depth import in_box_median_depth, in_box_median_points

BOX = torch.tensor([[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]])


def _rays(weights: list[list[float]]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Rays along +x from x = -3 with samples 1 unit apart: samples 2, 3, 4 (x = -1, 0, 1) are in the box."""
    w = torch.tensor(weights)
    t = torch.arange(w.shape[1], dtype=torch.float32).expand_as(w) + 0.0
    positions = torch.zeros(*w.shape, 3)
    positions[..., 0] = t - 3.0
    return w, positions, t


def test_faint_organ_in_front_of_a_wall_gets_its_own_depth() -> None:
    weights, positions, t = _rays([[0.0, 0.0, 0.0, 0.3, 0.0, 0.0, 0.7]])
    depth, opacity = in_box_median_depth(weights, positions, t, BOX)
    plain_median = t[0, int(torch.searchsorted(torch.cumsum(weights[0], 0), torch.tensor(0.5)))]
    assert plain_median == 6.0  # the whole ray's median is the wall
    assert depth.tolist() == [3.0]
    assert torch.allclose(opacity, torch.tensor([0.3]))


def test_median_among_in_box_samples_and_empty_rays() -> None:
    weights, positions, t = _rays([[0.5, 0.0, 0.1, 0.1, 0.3, 0.0, 0.0], [0.6, 0.4, 0.0, 0.0, 0.0, 0.0, 0.0]])
    depth, opacity = in_box_median_depth(weights, positions, t, BOX)
    assert depth.tolist() == [4.0, 6.0]  # half of 0.5 in-box weight is reached at x = 1; no in-box weight: last sample
    assert torch.allclose(opacity, torch.tensor([0.5, 0.0]))


def test_median_points_are_the_in_box_median_depths_samples() -> None:
    weights, positions, t = _rays([[0.0, 0.0, 0.0, 0.3, 0.0, 0.0, 0.7], [0.0, 0.0, 0.2, 0.2, 0.4, 0.0, 0.2],
                                   [0.5, 0.0, 0.0, 0.0, 0.0, 0.5, 0.0]])
    points, opacity = in_box_median_points(weights, positions, BOX)
    depth, same_opacity = in_box_median_depth(weights, positions, t, BOX)
    assert torch.equal(opacity, same_opacity)
    lit = opacity > 0
    assert torch.allclose(points[lit, 0], depth[lit] - 3.0)  # the rays start at x = -3 and run along +x
    assert points[1].tolist() == [0.0, 0.0, 0.0] and opacity[2] == 0.0

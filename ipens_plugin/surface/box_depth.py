"""What a ray sees inside a box: the median depth and opacity of its samples within the plant's box.

A 1-3 px leaf or stem in front of the booth is rendered semi-transparent by a CPU-sized
field: its weight along the ray is often 0.2-0.4 and the wall behind it takes the rest, so
the ray's median depth lands on the wall, ~1 m behind the organ. Counting only the weights
of samples inside the plant's box puts the depth on the organ, and the opacity in the box
says how much plant (or pot, or soil) the pixel shows.
"""

from __future__ import annotations

from typing import Tuple

import torch
from torch import Tensor


def in_box_weights(weights: Tensor, positions: Tensor, aabb: Tensor) -> Tensor:
    """[R, S] the rendering weights `weights` [R, S] of the samples at `positions` [R, S, 3] inside `aabb` [2, 3],
    0 for those outside."""
    inside = ((positions >= aabb[0]) & (positions <= aabb[1])).all(dim=-1)
    return weights * inside


def in_box_opacity(weights: Tensor, positions: Tensor, aabb: Tensor) -> Tensor:
    """[R] sum of the rendering weights `weights` [R, S] of the samples at `positions` [R, S, 3] inside `aabb` [2, 3]."""
    return in_box_weights(weights, positions, aabb).sum(dim=-1)


def in_box_median_index(weights: Tensor, positions: Tensor, aabb: Tensor) -> Tuple[Tensor, Tensor]:
    """(index [R, 1], opacity [R]): each ray's sample where the weights of its samples inside `aabb` [2, 3]
    reach half their sum, and that sum. `weights` [R, S], `positions` [R, S, 3], same frame as `aabb`."""
    box_weights = in_box_weights(weights, positions, aabb)
    opacity = box_weights.sum(dim=-1)
    cumulative = torch.cumsum(box_weights, dim=-1)
    half = (0.5 * opacity)[:, None]
    index = torch.searchsorted(cumulative.contiguous(), half.contiguous(), side="left").clamp(max=weights.shape[-1] - 1)
    return index, opacity


def in_box_median_depth(weights: Tensor, positions: Tensor, t_mid: Tensor, aabb: Tensor) -> Tuple[Tensor, Tensor]:
    """(depth [R], opacity [R]) of the samples inside `aabb` [2, 3], all in the same (training) frame.

    `weights` [R, S] are the rendering weights of samples at `positions` [R, S, 3] with ray
    distances `t_mid` [R, S]. The depth is the ray distance where the in-box weights reach
    half their sum (nerfstudio's median depth, restricted to the box); the opacity is that
    sum. A ray with no weight inside the box gets its last sample's distance and opacity 0.
    """
    index, opacity = in_box_median_index(weights, positions, aabb)
    depth = torch.gather(t_mid, -1, index)[:, 0]
    return torch.where(opacity <= 0, t_mid[:, -1], depth), opacity


def in_box_median_points(weights: Tensor, positions: Tensor, aabb: Tensor) -> Tuple[Tensor, Tensor]:
    """(points [R, 3], opacity [R]): each ray's median sample among those inside `aabb` [2, 3], and their weight.

    The position form of `in_box_median_depth`, for samples that come without ray distances
    (the model's `sample_weights`). A ray with no weight inside the box gets opacity 0.
    """
    index, opacity = in_box_median_index(weights, positions, aabb)
    return torch.gather(positions, 1, index[..., None].expand(-1, 1, 3))[:, 0], opacity

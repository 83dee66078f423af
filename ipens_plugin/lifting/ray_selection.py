"""Which rays of a masked frame the lifting renders, and what each one's vote weighs.

A voxel's score V_i = (1 + lambda) A_i / B - lambda needs B, the weighted views of that voxel,
from every ray through it, but rays far from every target's mask (soil, pot, walls: most of a
frame) add to B almost only where no target votes, where the score is -lambda whatever B is.
So the rays within `near_px` of a target pixel are all rendered, and of the others one in
`stride` x `stride` is, its vote weighed stride^2: an unbiased estimate of their share of B
(one view of a voxel that the lifting sees through dozens), at a fraction of the rendering.
The subsampling grid is shifted from frame to frame so that frames fill each other's gaps.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor


def lifting_ray_weights(labels: Tensor, frame_index: int, near_px: int, stride: int) -> Tensor:
    """[H, W] ray labels (>0 target, 0 none, -1 no information) -> [H, W] float vote weight, 0 = not rendered.

    Target pixels and pixels within `near_px` (Chebyshev distance) of one weigh 1; of the rest, the
    pixels on every `stride`-th row and column (offset by `frame_index`) weigh stride^2, the others 0.
    Pixels without information weigh 0. `stride` 1 renders every informative ray at weight 1.
    """
    if stride < 1 or near_px < 0:
        raise ValueError(f"lifting ray selection needs stride >= 1 and near_px >= 0, not {stride} and {near_px}")
    informative = labels >= 0
    if stride == 1:
        return informative.float()
    target = (labels > 0).float()[None, None]
    near = F.max_pool2d(target, 2 * near_px + 1, stride=1, padding=near_px)[0, 0] > 0
    rows = torch.arange(labels.shape[0], device=labels.device)
    cols = torch.arange(labels.shape[1], device=labels.device)
    on_grid = ((rows[:, None] + frame_index) % stride == 0) & ((cols[None, :] + frame_index // stride) % stride == 0)
    weight = torch.where(near, 1.0, torch.where(on_grid, float(stride * stride), 0.0))
    return torch.where(informative, weight, torch.zeros_like(weight))

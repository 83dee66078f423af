"""A starting density from the photos alone: where the views agree on a colour, something is there.

A thin organ the field has no density for is never learned: its colour is learned only where it has
weight, and its density pays off only once the colour is right, so the photo loss paints it onto the
booth behind it instead (a 3000-step wheat field rendered four of its five spikes, 3 px wide, at the
wall a metre behind them: optical depth 0.00-0.14 through each spike). Voxel colouring's old
observation breaks that circle: a point on a surface shows the same colour in most views that see it,
while a point of empty space shows whatever lies behind it, which changes from view to view. On the
generated wheat scene the share of views within 0.06 of a point's median colour is 0.42-0.60 on
spikes and stems (median over each organ's points) and 0.08-0.10 in empty space (95 % below
0.21-0.40). The log-density grids over the plant's box start with an offset that rises with that
share, and training keeps or removes it by the photo loss as usual.

Opt-in (`--pipeline.model.photo-prior-log-density 6`), because it helps one scene and hurts the other
(the README demo, one 3000-step run each, 2 cores of an AMD EPYC; docs/cpu.md): on the wheat scene the
true masks' 3D IoU went panicle 0.29 -> 0.85, stem 0.70 -> 0.82, leaf 0.50 -> 0.55 (clicks: panicle
0.19 -> 0.72), held-out PSNR 29.8 -> 29.2 dB; on the rice scene leaf 0.73 -> 0.71, stem 0.74 -> 0.78,
PSNR 29.1 -> 27.7 dB, and the haze it leaves in empty space (10 % of the box's empty space has a share
above 0.39) became stray points that took the stems' lengths from 11 % to 135 % error.
"""

from __future__ import annotations

from typing import Tuple

import numpy as np
import torch
from torch import Tensor

from ipens_plugin.geometry.cameras import project_points


def colour_agreement(
    points: Tensor, c2w_opengl: Tensor, intrinsics_fxfycxcy: Tensor, images: Tensor,
    tolerance: float = 0.06, chunk: int = 32768,
) -> Tensor:
    """[N] share of the views seeing each of `points` [N, 3] whose pixel lies within `tolerance` of the
    views' median colour there (every RGB channel; 0 where no view sees the point).

    `c2w_opengl` [F, 3, 4] (same frame as the points), `intrinsics_fxfycxcy` [F, 4] in pixels, `images`
    [F, H, W, 3] in [0, 1]; the nearest pixel is read. The median, not the mean, so that the views where
    another organ hides the point do not move the colour the others agree on."""
    n_views, height, width = images.shape[:3]
    flat = images.reshape(n_views, -1, 3)
    poses, intrinsics = c2w_opengl.double().numpy(), intrinsics_fxfycxcy.double().numpy()
    shares = []
    for start in range(0, len(points), chunk):
        batch = points[start : start + chunk].double().numpy()
        index = np.zeros((n_views, len(batch)), dtype=np.int64)
        seen = np.zeros((n_views, len(batch)), dtype=bool)
        for view in range(n_views):
            pixels, depth = project_points(batch, poses[view], intrinsics[view])
            x, y = pixels[:, 0], pixels[:, 1]
            seen[view] = (depth > 0) & (x >= 0) & (x < width) & (y >= 0) & (y < height)
            index[view] = np.where(seen[view], np.floor(y) * width + np.floor(x), 0).astype(np.int64)
        seen_t = torch.from_numpy(seen)
        colours = torch.gather(flat, 1, torch.from_numpy(index)[..., None].expand(-1, -1, 3))
        median = torch.where(seen_t[..., None], colours, torch.nan).nanmedian(dim=0).values
        agrees = ((colours - median[None]).abs().amax(dim=-1) < tolerance) & seen_t
        shares.append(agrees.sum(dim=0) / seen_t.sum(dim=0).clamp_min(1))
    return torch.cat(shares)


def box_lattice(aabb: Tensor, resolution: int) -> Tensor:
    """[R, R, R, 3] centres of a log-density grid over `aabb` [2, 3], indexed [z, y, x] as `grid_sample`
    (align_corners) reads a [1, 1, R, R, R] grid."""
    axes = [torch.linspace(float(aabb[0, a]), float(aabb[1, a]), resolution) for a in range(3)]
    z, y, x = torch.meshgrid(axes[2], axes[1], axes[0], indexing="ij")
    return torch.stack([x, y, z], dim=-1)


def prior_log_density(share: Tensor, strength: float, share_range: Tuple[float, float] = (0.2, 0.45)) -> Tensor:
    """Log-density offset: 0 below `share_range`[0], `strength` above [1], linear between."""
    lo, hi = share_range
    return strength * ((share - lo) / (hi - lo)).clamp(0.0, 1.0)

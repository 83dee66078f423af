"""The plant's box, found from the cameras alone: the volume that (nearly) every view sees.

A phenotyping capture orbits the plant and keeps it in frame, so the region inside
(almost) all view frusta is a tight box around the plant, pot and soil, with no click and
no geometry yet. IPENS uses it as the default box of the mask grid and of the radiance
field's fine feature planes, so their resolution is spent on the plant, not the booth.
A panicle at the top edge of the frames leaves some views, so the volume nearly every view
sees can cut it off: before lifting, the mask grid's box grows to hold the surfaces that the
targets' masks mark (`box_holding_targets`).
"""

from __future__ import annotations

from typing import List, Sequence, Tuple

import numpy as np
import torch
from torch import Tensor

from ipens_plugin.geometry.cameras import share_of_cameras_seeing


def common_view_box(
    c2w_opengl: Tensor,
    intrinsics_fxfycxcy: Tensor,
    sizes_wh: Tensor,
    search_aabb: Tensor,
    min_fraction: float = 0.9,
    samples_per_side: int = 64,
) -> Tensor:
    """[2, 3] box of the lattice points of `search_aabb` seen by >= `min_fraction` of the cameras.

    `c2w_opengl` [F, 3, 4] camera-to-world (OpenGL: -z forward, y up) in the same frame as
    `search_aabb` [2, 3]; `intrinsics_fxfycxcy` [F, 4] and `sizes_wh` [F, 2] in pixels. The
    box is grown by one lattice cell and clipped to `search_aabb`; when no point qualifies
    (cameras that do not share a view), `search_aabb` itself is returned.
    """
    search = search_aabb.detach().cpu().double().numpy()
    steps = [np.linspace(search[0, a], search[1, a], samples_per_side) for a in range(3)]
    points = np.stack(np.meshgrid(*steps, indexing="ij"), axis=-1).reshape(-1, 3)
    keep = share_of_cameras_seeing(
        points, c2w_opengl.detach().cpu().double().numpy(), intrinsics_fxfycxcy.detach().cpu().double().numpy(),
        sizes_wh.cpu().numpy(),
    ) >= min_fraction
    if not keep.any():
        return search_aabb.float()
    cell = (search[1] - search[0]) / (samples_per_side - 1)
    kept = points[keep]
    lo = np.maximum(kept.min(axis=0) - cell, search[0])
    hi = np.minimum(kept.max(axis=0) + cell, search[1])
    return torch.from_numpy(np.stack([lo, hi])).float()


def box_holding_targets(
    box: np.ndarray,
    surfaces: Sequence[np.ndarray],
    limit: np.ndarray,
    min_outside: float = 0.1,
    quantile: float = 0.05,
    margin: float = 0.0,
) -> Tuple[np.ndarray, List[float]]:
    """`box` [2, 3] grown to hold the surfaces of the targets whose masks reach outside it, and each
    target's fraction of surface points that lay outside the original `box`.

    `surfaces[i]` [P_i, 3] are surface points of target i's masked pixels (same frame as `box`).
    A target with at least `min_outside` of its points outside adds the `quantile`..1-`quantile`
    range of its points on each axis, plus `margin`: the quantiles keep the few mask-edge pixels
    whose rays end on the floor behind an organ from dragging the box there. The result is
    clipped to `limit` [2, 3].
    """
    lo, hi = np.array(box[0], np.float64), np.array(box[1], np.float64)
    fractions: List[float] = []
    for points in surfaces:
        points = np.asarray(points, np.float64).reshape(-1, 3)
        if len(points) == 0:
            fractions.append(0.0)
            continue
        outside = ~((points >= box[0]) & (points <= box[1])).all(axis=1)
        fractions.append(float(outside.mean()))
        if outside.mean() >= min_outside:
            lo = np.minimum(lo, np.quantile(points, quantile, axis=0) - margin)
            hi = np.maximum(hi, np.quantile(points, 1 - quantile, axis=0) + margin)
    return np.stack([np.maximum(lo, limit[0]), np.minimum(hi, limit[1])]), fractions

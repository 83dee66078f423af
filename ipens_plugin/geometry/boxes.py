"""The plant's box, found from the cameras alone: the volume that (nearly) every view sees.

A phenotyping capture orbits the plant and keeps it in frame, so the region inside
(almost) all view frusta is a tight box around the plant, pot and soil, with no click and
no geometry yet. IPENS uses it as the default box of the mask grid and of the radiance
field's fine feature planes, so their resolution is spent on the plant, not the booth.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from ipens_plugin.geometry.cameras import project_points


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
    seen = np.zeros(len(points), dtype=np.int32)
    for c2w, intrinsics, (width, height) in zip(
        c2w_opengl.detach().cpu().double().numpy(), intrinsics_fxfycxcy.detach().cpu().double().numpy(), sizes_wh.tolist()
    ):
        pixels, depth = project_points(points, c2w, intrinsics)
        x, y = pixels[:, 0], pixels[:, 1]
        seen += (depth > 0) & (x >= 0) & (x < width) & (y >= 0) & (y < height)
    keep = seen >= min_fraction * len(c2w_opengl)
    if not keep.any():
        return search_aabb.float()
    cell = (search[1] - search[0]) / (samples_per_side - 1)
    kept = points[keep]
    lo = np.maximum(kept.min(axis=0) - cell, search[0])
    hi = np.minimum(kept.max(axis=0) + cell, search[1])
    return torch.from_numpy(np.stack([lo, hi])).float()

"""The plant's box, found from the cameras alone: the volume that (nearly) every view sees.

A phenotyping capture orbits the plant and keeps it in frame, so the region inside
(almost) all view frusta is a tight box around the plant, pot and soil, with no click and
no geometry yet. IPENS uses it as the default box of the mask grid and of the radiance
field's fine feature planes, so their resolution is spent on the plant, not the booth.
"""

from __future__ import annotations

import torch
from torch import Tensor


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
    search_aabb = search_aabb.double()
    steps = [torch.linspace(float(search_aabb[0, a]), float(search_aabb[1, a]), samples_per_side) for a in range(3)]
    points = torch.stack(torch.meshgrid(*steps, indexing="ij"), dim=-1).reshape(-1, 3).double()
    seen = torch.zeros(len(points), dtype=torch.int32)
    for c2w, (fx, fy, cx, cy), (width, height) in zip(c2w_opengl.double(), intrinsics_fxfycxcy.double(), sizes_wh):
        local = (points - c2w[:, 3]) @ c2w[:, :3]
        depth = -local[:, 2]
        u = fx * local[:, 0] / depth.clamp_min(1e-9) + cx
        v = -fy * local[:, 1] / depth.clamp_min(1e-9) + cy
        seen += ((depth > 0) & (u >= 0) & (u < float(width)) & (v >= 0) & (v < float(height))).int()
    keep = seen >= min_fraction * len(c2w_opengl)
    if not keep.any():
        return search_aabb.float()
    cell = (search_aabb[1] - search_aabb[0]) / (samples_per_side - 1)
    kept = points[keep]
    lo = torch.maximum(kept.min(dim=0).values - cell, search_aabb[0])
    hi = torch.minimum(kept.max(dim=0).values + cell, search_aabb[1])
    return torch.stack([lo, hi]).float()

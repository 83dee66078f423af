"""The N-channel voxel grid V of the paper's "3D Mask Representation".

Values live on the grid's corner points over an axis-aligned box of nerfstudio's
training frame (align-corners convention: index 0 sits on `aabb[0]`, index R-1 on
`aabb[1]`). Channel k holds the mask score of the k-th target; a ray's mask is
M(r) = sum_i w_i V(x_i) with trilinear lookup. Scores are stored as float16: the grid
of 64 targets at 128^3 is 268 MB rather than 537 MB, and a score needs no more digits.
"""

from __future__ import annotations

from typing import Any, Dict, List, Sequence, Tuple

import torch
import torch.nn.functional as F
from torch import Tensor, nn


def trilinear_corners(positions: Tensor, aabb: Tensor, resolution: int) -> Tuple[Tensor, Tensor]:
    """Flat corner indices [P, 8] and trilinear weights [P, 8] of training-frame points [P, 3].

    Points outside the box get weight 0 (their indices are clamped to stay valid).
    Flat index = (iz * R + iy) * R + ix, matching a [R, R, R] array indexed [z, y, x].
    """
    extent = (aabb[1] - aabb[0]).clamp_min(1e-12)
    continuous = (positions - aabb[0]) / extent * (resolution - 1)
    inside = ((continuous >= 0) & (continuous <= resolution - 1)).all(dim=-1)
    base = continuous.floor().clamp(0, resolution - 2)
    frac = (continuous - base).clamp(0, 1)
    base = base.long()
    indices, weights = [], []
    for dz in (0, 1):
        for dy in (0, 1):
            for dx in (0, 1):
                ix, iy, iz = base[:, 0] + dx, base[:, 1] + dy, base[:, 2] + dz
                wx = frac[:, 0] if dx else 1 - frac[:, 0]
                wy = frac[:, 1] if dy else 1 - frac[:, 1]
                wz = frac[:, 2] if dz else 1 - frac[:, 2]
                indices.append((iz * resolution + iy) * resolution + ix)
                weights.append(wx * wy * wz)
    corner_weights = torch.stack(weights, dim=-1) * inside[:, None].to(positions.dtype)
    return torch.stack(indices, dim=-1), corner_weights


def query_grid(values: Tensor, aabb: Tensor, positions: Tensor) -> Tensor:
    """Trilinear lookup of a [N, R, R, R] grid at training-frame points [..., 3] -> [..., N] (0 outside)."""
    shape = positions.shape[:-1]
    flat = positions.reshape(-1, 3)
    normalised = (flat - aabb[0]) / (aabb[1] - aabb[0]).clamp_min(1e-12) * 2 - 1
    sampled = F.grid_sample(
        values[None].to(flat.dtype),
        normalised.view(1, -1, 1, 1, 3),
        mode="bilinear",
        padding_mode="zeros",
        align_corners=True,
    )
    return sampled.view(values.shape[0], -1).transpose(0, 1).reshape(*shape, values.shape[0])


class MaskGrid(nn.Module):
    """The model's N-channel mask grid, saved in the checkpoint with its target ids and labels.

    Empty (N = 0) until lifting has run. Loading a checkpoint resizes it to the stored shape,
    so a pipeline built before lifting can load a lifted checkpoint.
    """

    def __init__(self, resolution: int, aabb: Tensor) -> None:
        super().__init__()
        self.resolution = int(resolution)
        self.register_buffer("aabb", aabb.detach().clone().float())
        self.register_buffer("scores", torch.zeros(0, resolution, resolution, resolution, dtype=torch.float16))
        self.target_ids: List[int] = []
        self.labels: List[str] = []
        self.surface_pixels: List[int] = []
        """Per target, how many of its masked pixels (every other pixel) showed an opaque surface when it was
        lifted: what its masks imply, against which the export judges a target's points (empty for grids
        lifted before this was kept)."""

    @property
    def num_targets(self) -> int:
        return int(self.scores.shape[0])

    @property
    def is_empty(self) -> bool:
        return self.num_targets == 0

    def set_scores(self, scores: Tensor, aabb: Tensor, target_ids: List[int], labels: List[str],
                   surface_pixels: Sequence[int] = ()) -> None:
        """Install lifted scores [N, R, R, R] over `aabb` (training frame) for targets `target_ids`."""
        if scores.shape[0] != len(target_ids) or len(target_ids) != len(labels):
            raise ValueError("mask grid: scores, target ids and labels must have the same length")
        if surface_pixels and len(surface_pixels) != len(target_ids):
            raise ValueError("mask grid: one surface pixel count per target")
        self.resolution = int(scores.shape[-1])
        self.scores = scores.detach().to(device=self.aabb.device, dtype=torch.float16)
        self.aabb = aabb.detach().to(self.aabb.device).float()
        self.target_ids = [int(t) for t in target_ids]
        self.labels = [str(label) for label in labels]
        self.surface_pixels = [int(n) for n in surface_pixels]

    def query(self, positions: Tensor) -> Tensor:
        """Scores of every target at training-frame points [..., 3] -> [..., N]."""
        return query_grid(self.scores, self.aabb, positions)

    def claimable(self, positions: Tensor, reach: float, score_threshold: float = 0.0) -> Tensor:
        """[P] bool: whether some target scores above `score_threshold` within `reach` (training units, per axis)
        of each training-frame point [P, 3], so that the point, moved that far, could belong to it.

        The export refines only such points: one that no target can claim stays background wherever
        its depth refinement would move it. Exact, not a guess: a point's score interpolates the 8
        corners of its cell, so the targets' corners dilated by the reach plus one cell cover every
        position that could score above the threshold.
        """
        resolution = self.scores.shape[-1]
        cell = ((self.aabb[1] - self.aabb[0]) / (resolution - 1)).min().clamp_min(1e-12)
        radius = int(torch.ceil(reach / cell)) + 1
        reached = (self.scores > score_threshold).any(dim=0).float()[None, None]
        for kernel in ((2 * radius + 1, 1, 1), (1, 2 * radius + 1, 1), (1, 1, 2 * radius + 1)):  # a cube, axis by axis
            reached = F.max_pool3d(reached, kernel_size=kernel, stride=1, padding=tuple(k // 2 for k in kernel))
        reached = reached[0, 0] > 0
        continuous = (positions - self.aabb[0]) / (self.aabb[1] - self.aabb[0]).clamp_min(1e-12) * (resolution - 1)
        inside = ((continuous >= 0) & (continuous <= resolution - 1)).all(dim=-1)
        index = continuous.floor().long().clamp(0, resolution - 1)
        return inside & reached[index[:, 2], index[:, 1], index[:, 0]]

    def get_extra_state(self) -> Dict[str, Any]:
        return {"target_ids": list(self.target_ids), "labels": list(self.labels), "resolution": self.resolution,
                "surface_pixels": list(self.surface_pixels)}

    def set_extra_state(self, state: Dict[str, Any]) -> None:
        self.target_ids = [int(t) for t in state["target_ids"]]
        self.labels = [str(label) for label in state["labels"]]
        self.resolution = int(state["resolution"])
        self.surface_pixels = [int(n) for n in state.get("surface_pixels", [])]

    def _load_from_state_dict(self, state_dict: Dict[str, Any], prefix: str, *args: Any, **kwargs: Any) -> None:
        stored = state_dict.get(prefix + "scores")
        if stored is not None and stored.shape != self.scores.shape:
            self.scores = torch.zeros(stored.shape, dtype=torch.float16, device=self.aabb.device)
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

"""Mask inverse rendering: lifting the 2D masks of N targets into the N-channel grid.

The paper's loss, per target i and ray r with rendered mask M_i(r) = sum_s w_s V_i(x_s):

    L_proj = -sum M_i^SAM(r) M_i(r) + lambda * sum (1 - M_i^SAM(r)) M_i(r)

is linear in V. Its gradient therefore does not depend on V, and SGD from V = 0 only
ever adds up the same per-ray votes. `VoteAccumulator` computes that sum in one pass
without autograd: each sample of each ray votes with weight w_s * trilinear weight for
its label's channel (A_i) and for the total seen there (B). Because a pixel carries one
label, the cost is that of one scatter per sample whatever the number of targets, and
memory is N grid channels, not N x rays x samples. The score is

    V_i = (1 + lambda) * A_i / B - lambda,

the SGD direction normalised by how much each voxel was seen, in [-lambda, 1]; V_i > 0
means target i wins more than lambda / (1 + lambda) of the weighted views of that voxel.
`lift_sgd` is the paper's optimisation, kept as the reference.

Label convention for rays: 1..N = channel (target) index, 0 = none of the targets,
-1 = no information (that frame has no mask), which votes for nothing.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Dict, Iterable, Literal, Optional, Sequence, Tuple, Union

import torch
from torch import Tensor

from ipens_plugin.lifting.grid import query_grid, trilinear_corners


@dataclass
class LiftingConfig:
    """How the 2D masks become the N-channel grid (`--pipeline.lifting.*`)."""

    method: Literal["linear", "sgd"] = "linear"
    """linear: one pass of votes (fast, default); sgd: the paper's SGD on L_proj."""
    penalty_lambda: float = 0.3
    """lambda of L_proj: weight of the penalty for mask outside the 2D mask. A voxel joins target i when more
    than lambda / (1 + lambda) of its weighted views say i: 0.3 (23 %) keeps thin organs that a
    partly transparent field also shows in views of what lies behind them (docs/how-it-works.md)."""
    class_penalty_lambda: Tuple[Tuple[str, float], ...] = (("grain", 0.05),)
    """Per-class lambdas that replace `penalty_lambda` for targets of that label: a grain is 1-2 px in
    most views, so few of the views through its voxels hit it."""
    sgd_lr: float = 0.1
    """SGD learning rate (only for `--pipeline.lifting.method sgd`)."""
    chunk_rays: int = 1 << 14
    """Rays rendered at once while lifting (the paper's 2^14)."""
    near_target_px: int = 3
    """Rays within this many pixels of a target's mask are all rendered (lifting/ray_selection.py)."""
    far_ray_stride: int = 2
    """Of the rays farther from every target, one in stride x stride is rendered, its vote weighed stride^2;
    1 renders every ray (the paper's lifting)."""
    grid_bounds: Optional[Tuple[float, float, float, float, float, float]] = None
    """Crop of the mask grid: x0 y0 z0 x1 y1 z1 in the dataset frame and units; default the plant's box
    (the volume nearly every camera sees, geometry/boxes.py)."""

    def lambdas(self, labels: Sequence[str]) -> Tensor:
        """[N] lambda of each target, from its label (case-insensitive)."""
        by_class: Dict[str, float] = {label.lower(): value for label, value in self.class_penalty_lambda}
        return torch.tensor([by_class.get(label.lower(), self.penalty_lambda) for label in labels])


@dataclass
class RayChunk:
    """Samples of a chunk of rays from the radiance field, with each ray's 2D label."""

    positions: Tensor
    """[R, S, 3] sample positions in the training frame."""
    weights: Tensor
    """[R, S] volume-rendering weights w_s."""
    labels: Tensor
    """[R] long: 1..N target channel, 0 none, -1 no information."""


class VoteAccumulator:
    """One-pass linear lifting of many targets at once."""

    def __init__(self, num_targets: int, resolution: int, aabb: Tensor) -> None:
        self.num_targets = num_targets
        self.resolution = resolution
        self.aabb = aabb.float()
        n_voxels = resolution**3
        self.votes = torch.zeros(num_targets * n_voxels, dtype=torch.float32, device=aabb.device)
        self.support = torch.zeros(n_voxels, dtype=torch.float32, device=aabb.device)

    def add(self, chunk: RayChunk) -> None:
        """Accumulate the votes of one chunk of rays."""
        informative = chunk.labels >= 0
        if not informative.any():
            return
        positions = chunk.positions[informative]
        weights = chunk.weights[informative]
        labels = chunk.labels[informative]
        n_samples = positions.shape[1]
        indices, corner_weights = trilinear_corners(positions.reshape(-1, 3), self.aabb, self.resolution)
        contributions = corner_weights * weights.reshape(-1, 1)
        self.support.index_add_(0, indices.reshape(-1), contributions.reshape(-1))
        labelled = (labels > 0).repeat_interleave(n_samples)
        if labelled.any():
            channel = (labels - 1).clamp_min(0).repeat_interleave(n_samples)[labelled]
            offsets = channel[:, None] * self.resolution**3 + indices[labelled]
            self.votes.index_add_(0, offsets.reshape(-1), contributions[labelled].reshape(-1))

    def scores(self, lam: Union[float, Tensor], min_support: float = 1e-6) -> Tensor:
        """V_i = (1 + lambda_i) A_i / B - lambda_i as [N, R, R, R]; unseen voxels get -lambda_i.

        `lam` is one lambda for every target or one per target [N].
        """
        r = self.resolution
        votes = self.votes.view(self.num_targets, -1)
        seen = self.support > min_support
        fraction = torch.where(seen, votes / self.support.clamp_min(min_support), torch.zeros_like(votes))
        lam = torch.as_tensor(lam, dtype=votes.dtype, device=votes.device).reshape(-1, 1)
        return ((1 + lam) * fraction - lam).view(self.num_targets, r, r, r)


def render_masks(values: Tensor, aabb: Tensor, positions: Tensor, weights: Tensor) -> Tensor:
    """M(r) = sum_s w_s V(x_s) for all channels: [R, S, 3] and [R, S] -> [R, N]."""
    sampled = query_grid(values, aabb, positions)
    return (weights[..., None] * sampled).sum(dim=-2)


def projection_loss(rendered: Tensor, labels: Tensor, lam: Union[float, Tensor]) -> Tensor:
    """The paper's L_proj summed over targets, for rendered masks [R, N] and ray labels [R]; `lam` scalar or [N]."""
    informative = labels >= 0
    rendered = rendered[informative]
    labels = labels[informative]
    channels = torch.arange(1, rendered.shape[1] + 1, device=labels.device)
    target = (labels[:, None] == channels[None]).to(rendered.dtype)
    lam = torch.as_tensor(lam, dtype=rendered.dtype, device=rendered.device)
    return -(target * rendered).sum() + (lam * (1 - target) * rendered).sum()


def lift_sgd(
    chunks: Iterable[RayChunk], num_targets: int, resolution: int, aabb: Tensor, lam: Union[float, Tensor],
    lr: float = 0.1,
) -> Tensor:
    """The paper's lifting: SGD on L_proj over chunks of rays, from V = 0. Returns raw V [N, R, R, R]."""
    values = torch.zeros(num_targets, resolution, resolution, resolution, device=aabb.device, requires_grad=True)
    optimiser = torch.optim.SGD([values], lr=lr)
    for chunk in chunks:
        optimiser.zero_grad(set_to_none=True)
        loss = projection_loss(render_masks(values, aabb, chunk.positions, chunk.weights), chunk.labels, lam)
        loss.backward()
        optimiser.step()
    return values.detach()


def assign_instances(scores: Tensor, threshold: float = 0.0) -> Tuple[Tensor, Tensor]:
    """Per point, the channel with the highest score above `threshold` (1..N), else 0; and that score.

    scores: [P, N]. Returns instance [P] long and score [P] float (the best score, also for 0).
    """
    if scores.shape[-1] == 0:
        return torch.zeros(scores.shape[0], dtype=torch.long), torch.zeros(scores.shape[0])
    best, index = scores.max(dim=-1)
    instance = torch.where(best > threshold, index + 1, torch.zeros_like(index))
    return instance, best

"""Mip-NeRF 360's distortion loss with prefix sums: O(samples) per ray where nerfstudio's is O(samples^2).

nerfstudio's `lossfun_distortion` forms every pair of a ray's samples, [rays, S, S] tensors
and their backward; for ipens-lite's 2048 rays x 32 samples that is 8 MB tensors a step. For
bin midpoints u sorted along the ray, sum_ij w_i w_j |u_i - u_j| = 2 sum_i w_i (u_i W_i - U_i)
with W_i, U_i the sums of w_j and w_j u_j over the samples before i (the paper's own
rewriting), so two cumulative sums give the same value and gradient (tests/test_distortion_loss.py;
forward + backward 2.5 -> 0.7 ms on 2 cores, AMD EPYC). nerfacto's bins are sorted, IPENS's box samples too.
"""

from __future__ import annotations

from typing import List

import torch
from nerfstudio.cameras.rays import RaySamples
from nerfstudio.model_components.losses import ray_samples_to_sdist
from torch import Tensor


def ray_distortion(edges: Tensor, weights: Tensor) -> Tensor:
    """[..., S + 1] sorted bin edges and [..., S] weights -> [...] distortion of each ray (inter- plus intra-bin)."""
    midpoints = (edges[..., 1:] + edges[..., :-1]) / 2
    weighted = weights * midpoints
    weight_before = torch.cumsum(weights, dim=-1) - weights
    weighted_before = torch.cumsum(weighted, dim=-1) - weighted
    inter = 2 * torch.sum(weighted * weight_before - weights * weighted_before, dim=-1)
    intra = torch.sum(weights**2 * (edges[..., 1:] - edges[..., :-1]), dim=-1) / 3
    return inter + intra


def distortion_loss(weights_list: List[Tensor], ray_samples_list: List[RaySamples]) -> Tensor:
    """nerfstudio's `distortion_loss` (the final samples' mean distortion in spacing units), same arguments."""
    return ray_distortion(ray_samples_to_sdist(ray_samples_list[-1]), weights_list[-1][..., 0]).mean()

"""Exploring samples in the plant's box while training: how a field finds organs its proposal never saw.

nerfacto places its field's few samples per ray where the proposal network puts weight, and
the proposal learns only from the field's weights. An organ the field has no density for
yet is never sampled, so it never gets density: on a tall rice plant (issue 21) the proposal
samples of the rays through 1-2 px grains came within 0.45 cm of a grain on 68 % of the
rays, the 24 field samples drawn from it on 13 %, and the field's density at every true
grain point stayed 0 after 3000 steps, with or without more rays on the grains. Adding a few
stratified samples where each ray crosses the plant's box, while training, lets the photo
loss put density wherever an organ is; the proposal then learns it from the field's weights
(its interlevel loss), so rendering needs no extra samples.
"""

from __future__ import annotations

from typing import Callable, List, Optional, Tuple

import torch
from nerfstudio.cameras.rays import RayBundle, RaySamples
from nerfstudio.model_components.ray_samplers import ProposalNetworkSampler
from nerfstudio.utils.math import intersect_aabb
from torch import Tensor


def with_box_samples(ray_bundle: RayBundle, ray_samples: RaySamples, aabb: Tensor, num_samples: int,
                     spacing_fn: Callable[[Tensor], Tensor]) -> RaySamples:
    """`ray_samples` (bins in the sampler's spacing, as nerfstudio's PDF sampler makes them) with their bins cut
    at `num_samples` stratified, jittered distances inside each ray's stretch through `aabb` [2, 3] (same frame
    as the rays): the sorted union of both sets of edges. Rays that miss the box get zero-width bins at their
    last edge, which carry no weight.

    `spacing_fn` is the initial sampler's map from distance to spacing; a spacing s in [0, 1] is
    (spacing_fn(t) - spacing_fn(near)) / (spacing_fn(far) - spacing_fn(near)), nerfstudio's convention.
    """
    assert ray_samples.spacing_starts is not None and ray_samples.spacing_ends is not None
    assert ray_samples.spacing_to_euclidean_fn is not None and ray_bundle.nears is not None
    edges = torch.cat([ray_samples.spacing_starts[..., 0], ray_samples.spacing_ends[..., -1:, 0]], dim=-1)
    t_in, t_out = intersect_aabb(ray_bundle.origins, ray_bundle.directions, aabb.reshape(-1).to(edges.device))
    hits = t_out > t_in
    t_in, t_out = torch.maximum(t_in, ray_bundle.nears[..., 0]), torch.minimum(t_out, ray_bundle.fars[..., 0])
    s_near, s_far = spacing_fn(ray_bundle.nears[..., 0]), spacing_fn(ray_bundle.fars[..., 0])

    def spacing(t: Tensor) -> Tensor:
        return ((spacing_fn(t) - s_near) / (s_far - s_near))

    s_in, s_out = spacing(torch.where(hits, t_in, ray_bundle.fars[..., 0])), spacing(torch.where(hits, t_out, ray_bundle.fars[..., 0]))
    strata = (torch.arange(num_samples, device=edges.device) + torch.rand(*edges.shape[:-1], num_samples, device=edges.device)) / num_samples
    extra = (s_in[..., None] + strata * (s_out - s_in)[..., None]).clamp(edges[..., :1], edges[..., -1:])
    bins, _ = torch.sort(torch.cat([edges, extra], dim=-1), dim=-1)
    bins = bins.detach()
    euclidean = ray_samples.spacing_to_euclidean_fn(bins)
    return ray_bundle.get_ray_samples(
        bin_starts=euclidean[..., :-1, None], bin_ends=euclidean[..., 1:, None],
        spacing_starts=bins[..., :-1, None], spacing_ends=bins[..., 1:, None],
        spacing_to_euclidean_fn=ray_samples.spacing_to_euclidean_fn,
    )


class BoxExploringProposalSampler(ProposalNetworkSampler):
    """nerfstudio's ProposalNetworkSampler whose field samples, while training, also cut the plant's box."""

    def __init__(self, *args, box_aabb: Tensor, num_box_samples: int, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.box_aabb = box_aabb.detach().clone().float()
        """Training-frame box [2, 3]; a plain attribute, not a buffer, so checkpoints keep their keys."""
        self.num_box_samples = int(num_box_samples)

    def generate_ray_samples(
        self, ray_bundle: Optional[RayBundle] = None, density_fns: Optional[List[Callable]] = None,
    ) -> Tuple[RaySamples, List, List]:
        ray_samples, weights_list, ray_samples_list = super().generate_ray_samples(ray_bundle, density_fns)
        if self.training and self.num_box_samples > 0:
            assert ray_bundle is not None
            ray_samples = with_box_samples(ray_bundle, ray_samples, self.box_aabb, self.num_box_samples,
                                           self.initial_sampler.spacing_fn)
        return ray_samples, weights_list, ray_samples_list

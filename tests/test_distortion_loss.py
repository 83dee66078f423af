"""The prefix-sum distortion loss equals nerfstudio's pairwise one, value and gradient, on real ray samples."""

from __future__ import annotations

import torch
from nerfstudio.cameras.rays import RayBundle
from nerfstudio.model_components.losses import distortion_loss as pairwise_distortion_loss
from nerfstudio.model_components.ray_samplers import UniformLinDispPiecewiseSampler

from ipens_plugin.fields.box_sampling import with_box_samples
from ipens_plugin.fields.distortion_loss import distortion_loss


def test_prefix_sums_match_pairwise_loss_on_box_cut_samples() -> None:
    generator = torch.Generator().manual_seed(0)
    rays = 64
    bundle = RayBundle(
        origins=torch.randn(rays, 3, generator=generator) * 0.1 + torch.tensor([0.0, 0.0, -3.0]),
        directions=torch.nn.functional.normalize(torch.randn(rays, 3, generator=generator) * 0.2
                                                 + torch.tensor([0.0, 0.0, 1.0]), dim=-1),
        pixel_area=torch.ones(rays, 1), nears=torch.full((rays, 1), 0.05), fars=torch.full((rays, 1), 100.0),
    )
    sampler = UniformLinDispPiecewiseSampler(num_samples=24)
    samples = with_box_samples(bundle, sampler(bundle), torch.tensor([[-0.5] * 3, [0.5] * 3]), 8, sampler.spacing_fn)
    weights = torch.rand(rays, 32, 1, generator=generator)
    weights = (weights / weights.sum(dim=1, keepdim=True)).requires_grad_(True)
    reference_weights = weights.detach().clone().requires_grad_(True)
    ours = distortion_loss([weights], [samples])
    reference = pairwise_distortion_loss([reference_weights], [samples])
    ours.backward()
    reference.backward()
    assert reference > 1e-4
    torch.testing.assert_close(ours, reference, rtol=1e-5, atol=1e-7)
    torch.testing.assert_close(weights.grad, reference_weights.grad, rtol=1e-4, atol=1e-7)

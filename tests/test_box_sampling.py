"""Exploring samples in the plant's box: every training ray that crosses the box gets field samples there,
nerfstudio's own samples stay, and eval sampling is nerfstudio's unchanged."""

import torch
from nerfstudio.cameras.rays import RayBundle
from nerfstudio.model_components.ray_samplers import ProposalNetworkSampler, UniformLinDispPiecewiseSampler

from ipens_plugin.fields.box_sampling import BoxExploringProposalSampler, with_box_samples

BOX = torch.tensor([[-0.1, -0.1, -0.1], [0.1, 0.1, 0.1]])


def _rays(n: int = 64) -> RayBundle:
    """Rays from z = -2 towards +z: the first half through the box, the rest beside it (x = 0.5)."""
    origins = torch.zeros(n, 3)
    origins[:, 2] = -2.0
    origins[:, 0] = torch.where(torch.arange(n) < n // 2, torch.linspace(-0.09, 0.09, n), torch.tensor(0.5))
    directions = torch.zeros(n, 3)
    directions[:, 2] = 1.0
    return RayBundle(origins=origins, directions=directions, pixel_area=torch.ones(n, 1),
                     nears=torch.full((n, 1), 0.05), fars=torch.full((n, 1), 100.0))


def _concentrated_density(positions: torch.Tensor) -> torch.Tensor:
    """A proposal that only knows a wall far behind the box (what a field that has not seen an organ gives)."""
    return torch.where((positions[..., 2:3] > 3.0) & (positions[..., 2:3] < 3.5), 50.0, 0.0)


def test_rays_through_the_box_get_their_samples_there_and_keep_the_others():
    torch.manual_seed(0)  # nerfstudio's samplers jitter: a fixed draw keeps the proposal's own samples fixed
    rays = _rays()
    sampler = ProposalNetworkSampler(num_proposal_samples_per_ray=(64,), num_nerf_samples_per_ray=24,
                                     num_proposal_network_iterations=1)
    samples, _, _ = sampler(rays, density_fns=[_concentrated_density])
    inside_before = ((samples.frustums.get_positions() >= BOX[0]) & (samples.frustums.get_positions() <= BOX[1])).all(-1)
    explored = with_box_samples(rays, samples, BOX, 8, sampler.initial_sampler.spacing_fn)
    positions = explored.frustums.get_positions()
    inside = ((positions >= BOX[0]) & (positions <= BOX[1])).all(-1)
    assert explored.frustums.starts.shape[1] == 24 + 8
    through = torch.arange(len(inside)) < len(inside) // 2
    assert int(inside_before[through].sum(-1).max()) <= 1  # the proposal's samples skip the box
    assert bool((inside[through].sum(-1) >= 7).all())
    assert not bool(inside[~through].any())
    starts, ends = explored.frustums.starts[..., 0], explored.frustums.ends[..., 0]
    assert bool((ends >= starts).all()) and torch.allclose(starts[:, 1:], ends[:, :-1])
    before = torch.cat([samples.frustums.starts[..., 0], samples.frustums.ends[..., -1:, 0]], -1)
    after = torch.cat([starts, ends[:, -1:]], -1)
    for ray in range(len(before)):  # nerfstudio's own edges are all still there
        assert bool(torch.isclose(before[ray][:, None], after[ray][None, :], rtol=1e-5, atol=1e-5).any(-1).all())
    zero_width = (ends - starts)[~through] <= 1e-6
    assert bool((zero_width.sum(-1) >= 8).all())  # rays beside the box get empty bins, no weight


def test_the_exploring_sampler_samples_the_box_only_while_training():
    rays = _rays()
    kwargs = dict(num_proposal_samples_per_ray=(64,), num_nerf_samples_per_ray=24, num_proposal_network_iterations=1,
                  initial_sampler=UniformLinDispPiecewiseSampler(single_jitter=False))
    sampler = BoxExploringProposalSampler(box_aabb=BOX, num_box_samples=8, **kwargs)
    sampler.train()
    trained, _, _ = sampler(rays, density_fns=[_concentrated_density])
    sampler.eval()
    torch.manual_seed(0)
    evaluated, _, _ = sampler(rays, density_fns=[_concentrated_density])
    torch.manual_seed(0)
    reference, _, _ = ProposalNetworkSampler(**kwargs).eval()(rays, density_fns=[_concentrated_density])
    assert trained.frustums.starts.shape[1] == 32
    assert torch.equal(evaluated.frustums.starts, reference.frustums.starts)

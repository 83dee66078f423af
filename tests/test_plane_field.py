"""The plane field's CPU shortcuts compute what they replace, values and gradients.

Each reference is an independent path: nerfstudio's own `TriplaneEncoding` and
`SceneContraction`, and a direct `grid_sample` of the density grid.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from nerfstudio.field_components.encodings import TriplaneEncoding
from nerfstudio.field_components.spatial_distortions import SceneContraction

from ipens_plugin.fields.plane_field import LInfContraction, MultiPlaneEncoding, SceneAndObjectEncoding


def _points(count: int, scale: float = 1.0, seed: int = 0) -> torch.Tensor:
    generator = torch.Generator().manual_seed(seed)
    return (torch.rand(count, 3, generator=generator) * 2 - 1) * scale


def test_plane_encoding_matches_nerfstudio_triplane_per_resolution() -> None:
    encoding = MultiPlaneEncoding((8, 16), channels=6)
    assert encoding.groups == 2
    positions = _points(500, 0.98)
    references = []
    for planes in encoding.planes:
        triplane = TriplaneEncoding(resolution=planes.shape[-1], num_components=6, reduce="product")
        triplane.plane_coef.data.copy_(planes.detach())
        references.append(triplane(positions))  # it hands [-1, 1] coordinates to grid_sample as they are
    torch.testing.assert_close(encoding(positions), torch.cat(references, dim=-1), rtol=1e-5, atol=1e-6)


def test_plane_encoding_gradient_matches_ungrouped_lookup() -> None:
    encoding = MultiPlaneEncoding((8, 16), channels=4)
    positions = _points(300, 1.3)  # some outside [-1, 1]: border padding
    weights = torch.randn(300, encoding.out_dim, generator=torch.Generator().manual_seed(1))
    (encoding(positions) * weights).sum().backward()
    planes = [p.detach().clone().requires_grad_(True) for p in encoding.planes]
    coords = torch.stack([positions[:, [0, 1]], positions[:, [0, 2]], positions[:, [1, 2]]])[:, :, None, :]
    features = []
    for p in planes:
        sampled = F.grid_sample(p, coords, mode="bilinear", padding_mode="border", align_corners=True)[..., 0]
        features.append(torch.prod(sampled, dim=0).T)
    (torch.cat(features, dim=-1) * weights).sum().backward()
    for ours, reference in zip(encoding.planes, planes):
        torch.testing.assert_close(ours.grad, reference.grad, rtol=1e-5, atol=1e-6)


def test_linf_contraction_matches_nerfstudio() -> None:
    positions = _points(1000, 5.0).requires_grad_(True)
    reference_positions = positions.detach().clone().requires_grad_(True)
    ours = LInfContraction()(positions)
    reference = SceneContraction(order=float("inf"))(reference_positions)
    torch.testing.assert_close(ours, reference)
    ours.square().sum().backward()
    reference.square().sum().backward()
    torch.testing.assert_close(positions.grad, reference_positions.grad)


def test_density_offset_split_matches_direct_lookup() -> None:
    box = torch.tensor([[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]])
    encoding = SceneAndObjectEncoding((8,), (), channels=2, object_aabb=box, density_grid_resolution=6)
    with torch.no_grad():
        encoding.density_grid.normal_(generator=torch.Generator().manual_seed(2))
    in_box = _points(400, 1.1)  # 6^3 voxels <= 16 x 400 points: read as two batch entries
    weights = torch.randn(400, 1, generator=torch.Generator().manual_seed(3))
    (encoding._density_offset(in_box) * weights).sum().backward()
    grid = encoding.density_grid.detach().clone().requires_grad_(True)
    direct = F.grid_sample(grid, in_box.view(1, -1, 1, 1, 3), mode="bilinear", padding_mode="zeros", align_corners=True)
    (direct.view(-1, 1) * weights).sum().backward()
    torch.testing.assert_close(encoding._density_offset(in_box), direct.view(-1, 1).detach())
    torch.testing.assert_close(encoding.density_grid.grad, grid.grad, rtol=1e-5, atol=1e-6)

"""A radiance field built for CPUs: multi-resolution feature planes and a density grid over the plant's box.

On a CPU, nerfacto's torch hash grid spends its time in dozens of small element-wise
kernels per level (hashing, corner products, scatter-add of gradients). Three axis-aligned
feature planes per resolution (K-Planes style, product of the three, concatenated over
resolutions) are read and differentiated by one kernel per resolution (`cpu_lookup.py` on a
CPU, `grid_sample` elsewhere), with a few hundred thousand parameters instead of millions,
so a training step costs a fraction as much. Positions go through nerfacto's L-inf scene
contraction, so booth walls outside the camera orbit are represented too.

`PlaneField` is a drop-in nerfstudio Field for nerfacto's main field and
`PlaneDensityField` one for its proposal network: the model, the sampler, the losses
and the viewer stay nerfstudio's, and the same code runs on a GPU.
"""

from __future__ import annotations

from typing import Dict, List, Optional, Sequence, Tuple

import torch
import torch.nn.functional as F
from nerfstudio.cameras.rays import RaySamples
from nerfstudio.field_components.activations import trunc_exp
from nerfstudio.field_components.encodings import SHEncoding
from nerfstudio.field_components.field_heads import FieldHeadNames
from nerfstudio.field_components.spatial_distortions import SceneContraction
from nerfstudio.fields.base_field import Field
from torch import Tensor, nn

from ipens_plugin.fields import cpu_lookup

_PLANE_AXES = torch.tensor([[0, 1], [0, 2], [1, 2]])
"""Axes of the xy, xz and yz planes."""


class MultiPlaneEncoding(nn.Module):
    """Features of points in [-1, 1]^3: per resolution, the product of three bilinear plane lookups.

    nerfstudio's `TriplaneEncoding(reduce="product")` is one resolution of the same lookup (one
    `grid_sample` over the three planes; given the same planes its features are identical, and
    three of them ran as fast as this module's `grid_sample` path: 0.45 vs 0.47 s best of 15
    forward + backward passes of 131072 points at resolutions 64/128/256, 8 channels, 2 busy
    cores of an Intel Xeon). It is not used because it initialises the planes with
    0.1 * N(0, 1), so the product starts near zero (mean |feature| 1.5e-4) with random signs
    and each plane's gradient is scaled by the other two, where these planes start uniform in
    [0.1, 0.5] (products in [0.001, 0.125], as K-Planes initialises products); because it
    renames the parameters (`plane_coef` for `planes.N`), so fields trained so far would no
    longer load; and because several resolutions would still need this wrapper. Its padding is fixed to zeros, which would not matter here
    (contracted positions stay inside the scene planes).
    """

    def __init__(self, resolutions: Sequence[int], channels: int, padding_mode: str = "border") -> None:
        super().__init__()
        self.planes = nn.ParameterList([
            nn.Parameter(torch.empty(3, channels, r, r).uniform_(0.1, 0.5).to(memory_format=torch.channels_last))
            for r in resolutions
        ])
        """Stored channels last: the CPU kernel reads them without a copy (`cpu_lookup.py`)."""
        self.padding_mode = padding_mode
        self.channels = channels
        self.out_dim = channels * len(resolutions)

    def forward(self, positions: Tensor) -> Tensor:
        """[P, 3] in [-1, 1] -> [P, channels * len(resolutions)] (outside: border values, or 0 with "zeros").

        On a CPU, `cpu_lookup.triplane_products` reads the three planes of a resolution in one pass;
        elsewhere (a GPU, or positions that need gradients) one `grid_sample` over the three does.
        """
        if cpu_lookup.applies(self.planes[0], positions):
            return cpu_lookup.triplane_products(self.cpu_lookups(positions))
        coords = positions[:, _PLANE_AXES].permute(1, 0, 2).contiguous()[:, :, None, :]
        features = []
        for planes in self.planes:
            sampled = F.grid_sample(planes, coords, mode="bilinear", padding_mode=self.padding_mode, align_corners=True)
            xy, xz, yz = sampled.view(3, self.channels, -1)
            features.append((xy * xz * yz).T)
        return torch.cat(features, dim=-1)

    def cpu_lookups(self, positions: Tensor) -> List[cpu_lookup.Lookup]:
        """This encoding's lookups for `cpu_lookup.triplane_products`, which may serve several encodings at once."""
        border = self.padding_mode == "border"
        return [(planes, positions, border) for planes in self.planes]


class LInfContraction(SceneContraction):
    """nerfacto's L-inf scene contraction, with the L-inf norm taken as max |x|.

    `torch.linalg.norm(x, ord=inf, dim=-1)`, which `SceneContraction` calls, has no fast CPU
    path: 25 ms for 131072 positions against 0.2 ms for `abs().amax()` on an Intel Xeon
    (2 cores), which made it 15 % of an ipens-lite training step. Same values, same gradient.
    """

    def __init__(self) -> None:
        super().__init__(order=float("inf"))

    def forward(self, positions: Tensor) -> Tensor:
        magnitude = positions.abs().amax(dim=-1, keepdim=True)
        return torch.where(magnitude < 1, positions, (2 - 1 / magnitude) * (positions / magnitude))


class SceneAndObjectEncoding(nn.Module):
    """Contracted planes over the whole scene, fine planes and a density voxel grid over the object box.

    The planes' product cannot give every thin leaf its own density without ghosts where
    their projections overlap; a voxel grid of log-density over the object box can, and is
    one trilinear lookup (DVGO's explicit density). It starts at 0, so it only
    adds what the planes cannot express.
    """

    def __init__(
        self,
        resolutions: Sequence[int],
        object_resolutions: Sequence[int],
        channels: int,
        object_aabb: Tensor,
        density_grid_resolution: int = 0,
    ) -> None:
        super().__init__()
        self.contraction = LInfContraction()
        self.scene = MultiPlaneEncoding(resolutions, channels)
        self.object = MultiPlaneEncoding(object_resolutions, channels, padding_mode="zeros")
        r = density_grid_resolution
        self.density_grid = nn.Parameter(torch.zeros(1, 1, r, r, r)) if r > 0 else None
        self.register_buffer("object_aabb", object_aabb.detach().clone().float())
        self.out_dim = self.scene.out_dim + self.object.out_dim

    def forward(self, positions: Tensor) -> Tuple[Tensor, Tensor]:
        """Training-frame positions [..., 3] -> (features [P, out_dim], log-density offset [P, 1]), P = prod(...)."""
        flat = positions.reshape(-1, 3)
        in_scene = self.contraction(flat) / 2.0
        lo, hi = self.object_aabb
        in_box = (flat - lo) / (hi - lo) * 2.0 - 1.0
        if cpu_lookup.applies(self.scene.planes[0], in_scene):
            features = cpu_lookup.triplane_products(self.scene.cpu_lookups(in_scene) + self.object.cpu_lookups(in_box))
        elif len(self.object.planes):
            features = torch.cat([self.scene(in_scene), self.object(in_box)], dim=-1)
        else:
            features = self.scene(in_scene)
        if self.density_grid is None:
            return features, flat.new_zeros(len(flat), 1)
        return features, self._density_offset(in_box)

    def _density_offset(self, in_box: Tensor) -> Tensor:
        """Trilinear log-density offsets [P, 1] of box coordinates [P, 3] (0 outside the box)."""
        if cpu_lookup.applies(self.density_grid, in_box):
            return cpu_lookup.trilinear(self.density_grid, in_box)
        offset = F.grid_sample(
            self.density_grid, in_box.view(1, -1, 1, 1, 3), mode="bilinear", padding_mode="zeros", align_corners=True
        )
        return offset.view(-1, 1)


class PlaneField(Field):
    """nerfacto-compatible field: planes -> density + geometry feature; + view direction -> colour."""

    def __init__(
        self,
        object_aabb: Tensor,
        resolutions: Sequence[int] = (64, 128, 256),
        object_resolutions: Sequence[int] = (),
        density_grid_resolution: int = 0,
        channels: int = 8,
        hidden_dim: int = 32,
        geo_feat_dim: int = 15,
        hidden_dim_color: int = 32,
        direction_sh_levels: int = 4,
        average_init_density: float = 1.0,
    ) -> None:
        super().__init__()
        self.encoding = SceneAndObjectEncoding(
            resolutions, object_resolutions, channels, object_aabb, density_grid_resolution
        )
        self.geo_feat_dim = geo_feat_dim
        self.average_init_density = average_init_density
        self.mlp_base = nn.Sequential(
            nn.Linear(self.encoding.out_dim, hidden_dim), nn.ReLU(), nn.Linear(hidden_dim, 1 + geo_feat_dim)
        )
        self.direction_encoding = SHEncoding(levels=direction_sh_levels, implementation="torch")
        self.mlp_head = nn.Sequential(
            nn.Linear(geo_feat_dim + self.direction_encoding.get_out_dim(), hidden_dim_color),
            nn.ReLU(),
            nn.Linear(hidden_dim_color, 3),
            nn.Sigmoid(),
        )

    def get_density(self, ray_samples: RaySamples) -> Tuple[Tensor, Tensor]:
        features, offset = self.encoding(ray_samples.frustums.get_positions())
        h = self.mlp_base(features)
        h = torch.cat([h[:, :1] + offset, h[:, 1:]], dim=-1).view(*ray_samples.frustums.shape, -1)
        density_before_activation, geo_features = torch.split(h, [1, self.geo_feat_dim], dim=-1)
        density = self.average_init_density * trunc_exp(density_before_activation)
        return density, geo_features

    def get_outputs(
        self, ray_samples: RaySamples, density_embedding: Optional[Tensor] = None
    ) -> Dict[FieldHeadNames, Tensor]:
        assert density_embedding is not None
        directions = ray_samples.frustums.directions.reshape(-1, 3)
        encoded = self.direction_encoding((directions + 1.0) / 2.0)
        features = torch.cat([density_embedding.reshape(-1, self.geo_feat_dim), encoded], dim=-1)
        rgb = self.mlp_head(features).view(*ray_samples.frustums.shape, 3)
        return {FieldHeadNames.RGB: rgb}


class PlaneDensityField(Field):
    """Density-only planes for nerfacto's proposal sampler."""

    def __init__(
        self,
        object_aabb: Tensor,
        resolutions: Sequence[int] = (64, 128),
        object_resolutions: Sequence[int] = (),
        density_grid_resolution: int = 0,
        channels: int = 4,
        average_init_density: float = 1.0,
    ) -> None:
        super().__init__()
        self.encoding = SceneAndObjectEncoding(
            resolutions, object_resolutions, channels, object_aabb, density_grid_resolution
        )
        self.average_init_density = average_init_density
        self.decoder = nn.Linear(self.encoding.out_dim, 1)

    def get_density(self, ray_samples: RaySamples) -> Tuple[Tensor, None]:
        features, offset = self.encoding(ray_samples.frustums.get_positions())
        raw = (self.decoder(features) + offset).view(*ray_samples.frustums.shape, 1)
        return self.average_init_density * trunc_exp(raw), None

    def get_outputs(self, ray_samples: RaySamples, density_embedding: Optional[Tensor] = None) -> dict:
        return {}

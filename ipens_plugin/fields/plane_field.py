"""A radiance field built for CPUs: multi-resolution feature planes read with `grid_sample`.

On a CPU, nerfacto's torch hash grid spends its time in dozens of small element-wise
kernels per level (hashing, corner products, scatter-add of gradients). Three axis-aligned
feature planes per resolution (K-Planes style, product of the three, concatenated over
resolutions) are read and differentiated by one fused bilinear `grid_sample` kernel per
resolution, with a few hundred thousand parameters instead of millions, so a training
step costs a fraction as much. Positions go through nerfacto's L-inf scene contraction,
so booth walls outside the camera orbit are represented too.

`PlaneField` is a drop-in nerfstudio Field for nerfacto's main field and
`PlaneDensityField` one for its proposal network: the model, the sampler, the losses
and the viewer stay nerfstudio's, and the same code runs on a GPU.
"""

from __future__ import annotations

from typing import Dict, Optional, Sequence, Tuple

import torch
import torch.nn.functional as F
from nerfstudio.cameras.rays import RaySamples
from nerfstudio.field_components.activations import trunc_exp
from nerfstudio.field_components.encodings import SHEncoding
from nerfstudio.field_components.field_heads import FieldHeadNames
from nerfstudio.field_components.spatial_distortions import SceneContraction
from nerfstudio.fields.base_field import Field
from torch import Tensor, nn

_PLANE_AXES = ((0, 1), (0, 2), (1, 2))


class MultiPlaneEncoding(nn.Module):
    """Features of points in [-1, 1]^3: per resolution, the product of three bilinear plane lookups."""

    def __init__(self, resolutions: Sequence[int], channels: int) -> None:
        super().__init__()
        self.planes = nn.ParameterList(
            [nn.Parameter(torch.empty(3, channels, r, r).uniform_(0.1, 0.5)) for r in resolutions]
        )
        self.out_dim = channels * len(resolutions)

    def forward(self, positions: Tensor) -> Tensor:
        """[P, 3] in [-1, 1] -> [P, channels * len(resolutions)]."""
        coords = torch.stack([positions[:, list(axes)] for axes in _PLANE_AXES])[:, :, None, :]
        features = []
        for planes in self.planes:
            sampled = F.grid_sample(planes, coords, mode="bilinear", padding_mode="border", align_corners=True)
            features.append(sampled[..., 0].prod(dim=0).T)
        return torch.cat(features, dim=-1)


def _contract(ray_samples: RaySamples, contraction: SceneContraction) -> Tensor:
    """Contracted sample positions scaled to [-1, 1]^3, flattened to [P, 3]."""
    return (contraction(ray_samples.frustums.get_positions()) / 2.0).reshape(-1, 3)


class PlaneField(Field):
    """nerfacto-compatible field: planes -> density + geometry feature; + view direction -> colour."""

    def __init__(
        self,
        resolutions: Sequence[int] = (64, 128, 256),
        channels: int = 8,
        hidden_dim: int = 32,
        geo_feat_dim: int = 15,
        hidden_dim_color: int = 32,
        average_init_density: float = 1.0,
    ) -> None:
        super().__init__()
        self.contraction = SceneContraction(order=float("inf"))
        self.encoding = MultiPlaneEncoding(resolutions, channels)
        self.geo_feat_dim = geo_feat_dim
        self.average_init_density = average_init_density
        self.mlp_base = nn.Sequential(
            nn.Linear(self.encoding.out_dim, hidden_dim), nn.ReLU(), nn.Linear(hidden_dim, 1 + geo_feat_dim)
        )
        self.direction_encoding = SHEncoding(levels=4, implementation="torch")
        self.mlp_head = nn.Sequential(
            nn.Linear(geo_feat_dim + self.direction_encoding.get_out_dim(), hidden_dim_color),
            nn.ReLU(),
            nn.Linear(hidden_dim_color, 3),
            nn.Sigmoid(),
        )

    def get_density(self, ray_samples: RaySamples) -> Tuple[Tensor, Tensor]:
        positions = _contract(ray_samples, self.contraction)
        h = self.mlp_base(self.encoding(positions)).view(*ray_samples.frustums.shape, -1)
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
        self, resolutions: Sequence[int] = (64, 128), channels: int = 4, average_init_density: float = 1.0
    ) -> None:
        super().__init__()
        self.contraction = SceneContraction(order=float("inf"))
        self.encoding = MultiPlaneEncoding(resolutions, channels)
        self.average_init_density = average_init_density
        self.decoder = nn.Linear(self.encoding.out_dim, 1)

    def get_density(self, ray_samples: RaySamples) -> Tuple[Tensor, None]:
        positions = _contract(ray_samples, self.contraction)
        raw = self.decoder(self.encoding(positions)).view(*ray_samples.frustums.shape, 1)
        return self.average_init_density * trunc_exp(raw), None

    def get_outputs(self, ray_samples: RaySamples, density_embedding: Optional[Tensor] = None) -> dict:
        return {}

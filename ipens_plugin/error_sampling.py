"""Error-guided ray sampling: spend the CPU's few rays where the field is still wrong.

On 2 CPU cores a 10-minute training draws about two rays per training pixel. Walls and
floor converge in a fraction of that, while leaves and stems one to three pixels wide
stay half transparent. A per-image map of recent photometric error over small tiles
(the idea of Instant-NGP's error map) lets a share of every batch be drawn where the
error is, so thin organs get many more rays; the rest stays uniform, so no pixel is
forgotten and the map keeps learning where the error has gone. When the targets' masks are
known before training, another share comes from their pixels (`target_sampling.py`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Dict, Optional, Type, Union

import torch
from nerfstudio.data.pixel_samplers import PixelSampler, PixelSamplerConfig
from torch import Tensor

from ipens_plugin.target_sampling import TargetPixels


class ErrorMap:
    """Running photometric error per tile of `tile_px` x `tile_px` pixels of each training image."""

    def __init__(self, num_images: int, height_px: int, width_px: int, tile_px: int = 4, momentum: float = 0.7) -> None:
        self.tile_px = int(tile_px)
        self.height_px, self.width_px = int(height_px), int(width_px)
        self.tiles_hw = (-(-self.height_px // self.tile_px), -(-self.width_px // self.tile_px))
        self.momentum = float(momentum)
        self.errors = torch.ones(num_images, *self.tiles_hw)
        """Start uniform and high, so every tile is visited before the map is trusted."""

    def update(self, indices: Tensor, errors: Tensor) -> None:
        """Blend per-ray errors [N] of pixels `indices` [N, 3] (image, y px, x px) into their tiles."""
        image, ty, tx = indices[:, 0].long(), indices[:, 1].long() // self.tile_px, indices[:, 2].long() // self.tile_px
        old = self.errors[image, ty, tx]
        self.errors[image, ty, tx] = self.momentum * old + (1 - self.momentum) * errors.detach().float().cpu()

    def sample(self, n: int, generator: Optional[torch.Generator] = None) -> Tensor:
        """[n, 3] pixel indices (image, y px, x px) drawn with probability proportional to tile error."""
        flat = self.errors.reshape(-1).clamp_min(1e-8)
        tile = torch.multinomial(flat, n, replacement=True, generator=generator)
        th, tw = self.tiles_hw
        image, rest = tile // (th * tw), tile % (th * tw)
        jitter = torch.rand(n, 2, generator=generator)
        y = (rest // tw * self.tile_px + (jitter[:, 0] * self.tile_px).long()).clamp_max(self.height_px - 1)
        x = (rest % tw * self.tile_px + (jitter[:, 1] * self.tile_px).long()).clamp_max(self.width_px - 1)
        return torch.stack([image, y, x], dim=-1)


@dataclass
class ErrorGuidedPixelSamplerConfig(PixelSamplerConfig):
    """A pixel sampler that draws `error_fraction` of each batch from the error map, `target_fraction` from the
    targets' masked pixels (when masks are attached before training), the rest uniformly."""

    _target: Type = field(default_factory=lambda: ErrorGuidedPixelSampler)
    error_fraction: float = 0.5
    """Share of each batch drawn in proportion to recent error (0: nerfstudio's uniform sampler)."""
    tile_px: int = 4
    """Edge of an error-map tile, in pixels of the training images."""
    target_fraction: float = 0.25
    """Share of each batch drawn from the prompted targets' masked pixels, every target alike, when the masks
    exist before training (`masks` and `sam2` segmenters); 0: none."""
    target_dilation_px: int = 2
    """The targets' masks are grown by this many pixels before drawing from them (their outline is learned too)."""


class ErrorGuidedPixelSampler(PixelSampler):
    """nerfstudio's PixelSampler with part of each batch drawn from an ErrorMap.

    The map is indexed like the image batch it samples from (nerfstudio's cached batch holds
    the images in shuffled order, `image_idx` gives their camera indices); it is rebuilt
    whenever that batch changes. Images of different sizes come as a list, sampled one image
    at a time by nerfstudio; they get no map and are sampled uniformly.
    """

    config: ErrorGuidedPixelSamplerConfig

    def __init__(self, config: ErrorGuidedPixelSamplerConfig, **kwargs) -> None:
        super().__init__(config, **kwargs)
        self.error_map: Optional[ErrorMap] = None
        self._image_idx: Optional[Tensor] = None
        self._batch_position: Optional[Tensor] = None
        self.target_pixels: Optional[TargetPixels] = None

    def set_target_masks(self, channel_maps: Optional[Tensor]) -> None:
        """Draw `target_fraction` of each later batch from these masks' targets ([I, H, W] channel maps in camera
        order, docs of `TargetPixels`); None stops it."""
        pixels = None
        if channel_maps is not None and self.config.target_fraction > 0:
            pixels = TargetPixels(channel_maps, self.config.target_dilation_px)
        self.target_pixels = pixels if pixels is not None and len(pixels) else None

    def sample(self, image_batch: Dict) -> Dict:
        image_idx = image_batch["image_idx"].cpu()
        if self._image_idx is None or not torch.equal(image_idx, self._image_idx):
            self._image_idx = image_idx
            self._batch_position = torch.full((int(image_idx.max()) + 1,), -1, dtype=torch.long)
            self._batch_position[image_idx] = torch.arange(len(image_idx))
            images = image_batch["image"]
            self.error_map = (
                ErrorMap(images.shape[0], images.shape[1], images.shape[2], self.config.tile_px)
                if isinstance(images, Tensor)
                else None
            )
        return super().sample(image_batch)

    def record_errors(self, camera_indices: Tensor, errors: Tensor) -> None:
        """Per-ray errors [N] of a batch's `indices` [N, 3] (camera index, y px, x px) into the map."""
        if self.error_map is None or self._batch_position is None:
            return
        local = camera_indices.detach().cpu().long().clone()
        local[:, 0] = self._batch_position[local[:, 0]]
        self.error_map.update(local, errors)

    def sample_method(
        self,
        batch_size: int,
        num_images: int,
        image_height: int,
        image_width: int,
        mask: Optional[Tensor] = None,
        device: Union[torch.device, str] = "cpu",
    ) -> Tensor:
        if mask is not None or self.error_map is None:
            return super().sample_method(batch_size, num_images, image_height, image_width, mask, device)
        parts = []
        if self.target_pixels is not None and self._batch_position is not None:
            on_targets = self.target_pixels.sample(int(round(batch_size * self.config.target_fraction)))
            on_targets = on_targets[on_targets[:, 0] < len(self._batch_position)]
            on_targets[:, 0] = self._batch_position[on_targets[:, 0]]
            parts.append(on_targets[on_targets[:, 0] >= 0])  # images outside the cached batch are skipped
        n_error = int(round(batch_size * self.config.error_fraction))
        if n_error > 0:
            parts.append(self.error_map.sample(n_error))
        n_uniform = batch_size - sum(len(part) for part in parts)
        uniform = super().sample_method(n_uniform, num_images, image_height, image_width, None, device)
        return torch.cat([uniform] + [part.to(device) for part in parts])

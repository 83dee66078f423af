"""IPENSDataManager: nerfstudio's rays plus the cached 2D masks of every training frame.

Masks arrive as label images keyed by dataset frame index (transforms.json order), with
target ids as values. Here they become per-training-image channel maps at the training
images' resolution (1..N = channel of a target, 0 = none, -1 = no information), served
per camera for lifting (`camera_labels`).

It also finds the plant's box from the training cameras alone (`geometry/boxes.py`) and hands
it to the model in the train dataset's metadata, before the model is built.

The inputs were checked before this runs (`trainer.py`: `ipens_plugin.checks`, every image
decoded in full); an image that still fails while caching (a disk fault) is named by path.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple, Type

import cv2
import numpy as np
import torch
from nerfstudio.cameras.cameras import Cameras
from nerfstudio.cameras.rays import RayBundle
from nerfstudio.data.datamanagers.base_datamanager import VanillaDataManager, VanillaDataManagerConfig
from nerfstudio.data.dataparsers.nerfstudio_dataparser import NerfstudioDataParserConfig
from nerfstudio.data.datasets.base_dataset import InputDataset
from numpy.typing import NDArray
from torch import Tensor

from ipens_plugin.fields.target_opacity import TARGET_RAYS_KEY
from ipens_plugin.error_sampling import ErrorGuidedPixelSampler, ErrorGuidedPixelSamplerConfig
from ipens_plugin.geometry.boxes import common_view_box
from ipens_plugin.segmenters.base import FrameLabels

NO_INFORMATION = -1
OBJECT_AABB_KEY = "ipens_object_aabb"
"""Key of the plant's training-frame box [2, 3] in the train dataset's metadata (read by the model)."""


@dataclass
class IPENSDataManagerConfig(VanillaDataManagerConfig):
    """A ray datamanager that also holds the training images' 2D mask labels."""

    _target: Type = field(default_factory=lambda: IPENSDataManager)
    dataparser: NerfstudioDataParserConfig = field(default_factory=NerfstudioDataParserConfig)
    pixel_sampler: ErrorGuidedPixelSamplerConfig = field(default_factory=ErrorGuidedPixelSamplerConfig)


def channel_map(labels: np.ndarray, target_ids: Sequence[int], size_hw: Tuple[int, int]) -> np.ndarray:
    """Target-id label image -> channel map (1..N by position in `target_ids`, 0 otherwise) at `size_hw`."""
    lookup = {int(t): k + 1 for k, t in enumerate(target_ids)}
    channels = np.zeros(labels.shape, dtype=np.int16)
    for tid, k in lookup.items():
        channels[labels == tid] = k
    if channels.shape != tuple(size_hw):
        channels = cv2.resize(channels, (size_hw[1], size_hw[0]), interpolation=cv2.INTER_NEAREST)
    return channels


def pinhole_intrinsics(cameras: Cameras) -> Tensor:
    """[N, 4] fx, fy, cx, cy of nerfstudio cameras, in pixels: the layout IPENS's geometry functions take."""
    return torch.cat([cameras.fx, cameras.fy, cameras.cx, cameras.cy], dim=-1)


class ImageReadError(OSError):
    """An image of the dataset that could not be read while caching; the message names its path."""


class PathNamingDataset(InputDataset):
    """nerfstudio's InputDataset, whose image read errors say which file failed (PIL's do not)."""

    def get_numpy_image(self, image_idx: int) -> NDArray[np.uint8]:
        try:
            return super().get_numpy_image(image_idx)
        except (OSError, SyntaxError, ValueError) as err:
            path = self._dataparser_outputs.image_filenames[image_idx]
            raise ImageReadError(f"IPENS: cannot read image {path}: {err}") from err


class IPENSDataManager(VanillaDataManager[PathNamingDataset]):
    """VanillaDataManager + the attached masks as per-camera channel maps."""

    config: IPENSDataManagerConfig

    def setup_train(self) -> None:
        super().setup_train()
        self.train_masks: Optional[Tensor] = None
        self.mask_target_ids: List[int] = []
        """Target ids of the attached masks' channels 1..N."""
        self._last_train_batch: Optional[Dict] = None
        cameras = self.train_dataset.cameras
        self.train_dataset.metadata[OBJECT_AABB_KEY] = common_view_box(
            cameras.camera_to_worlds,
            pinhole_intrinsics(cameras),
            torch.cat([cameras.width, cameras.height], dim=-1),
            self.train_dataset.scene_box.aabb,
        )

    @property
    def data_dir(self) -> Path:
        return Path(self.config.data or self.config.dataparser.data)

    def train_frame_indices(self) -> List[int]:
        """Dataset frame index (transforms.json order) of each training image, matched by file name."""
        from ipens_plugin.formats.dataset import load_dataset_frames

        frames = load_dataset_frames(self.data_dir)
        by_path = {(self.data_dir / p).resolve(): i for i, p in enumerate(frames.file_paths)}
        return [by_path[Path(f).resolve()] for f in self.train_dataset.image_filenames]

    def attach_masks(self, labels: FrameLabels, target_ids: Sequence[int]) -> None:
        """Turn per-frame label images into channel maps of the training images."""
        cameras = self.train_dataset.cameras
        maps = []
        for image_index, frame_index in enumerate(self.train_frame_indices()):
            size_hw = (int(cameras.height[image_index]), int(cameras.width[image_index]))
            if frame_index in labels:
                maps.append(channel_map(labels[frame_index], target_ids, size_hw))
            else:
                maps.append(np.full(size_hw, NO_INFORMATION, dtype=np.int16))
        self.train_masks = torch.from_numpy(np.stack(maps)).to(self.device)
        self.mask_target_ids = [int(t) for t in target_ids]
        if isinstance(self.train_pixel_sampler, ErrorGuidedPixelSampler):
            self.train_pixel_sampler.set_target_masks(self.train_masks)

    def camera_labels(self, image_index: int) -> Tensor:
        """[H, W] channel map of training image `image_index` (all -1 before masks are attached)."""
        if self.train_masks is None:
            cameras = self.train_dataset.cameras
            shape = (int(cameras.height[image_index]), int(cameras.width[image_index]))
            return torch.full(shape, NO_INFORMATION, dtype=torch.int16, device=self.device)
        return self.train_masks[image_index]

    def next_train(self, step: int) -> Tuple[RayBundle, Dict]:
        ray_bundle, batch = super().next_train(step)
        if self.train_masks is not None:
            camera, y, x = batch["indices"].long().to(self.train_masks.device).unbind(-1)
            batch[TARGET_RAYS_KEY] = self.train_masks[camera, y, x] > 0
        self._last_train_batch = batch
        return ray_bundle, batch

    def record_train_errors(self, rgb: Tensor) -> None:
        """Tell an error-guided pixel sampler how wrong the last batch's rendered colours `rgb` [N, 3] were."""
        sampler = self.train_pixel_sampler
        batch = self._last_train_batch
        if not isinstance(sampler, ErrorGuidedPixelSampler) or batch is None:
            return
        target = batch["image"][..., :3].to(rgb.device)
        sampler.record_errors(batch["indices"], ((rgb.detach() - target) ** 2).mean(dim=-1))

"""Rendering any frame of the dataset through the trained model, with results in the dataset frame.

The segmenters, the export and the viewer all need "what the field sees from camera k":
colour, opacity, the surface point of each pixel and, once lifted, each target's mask.
Cameras are those of transforms.json (all frames, held-out ones too), moved into the
training frame once here; surface points come back in the dataset frame.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np
import torch
from nerfstudio.cameras.cameras import Cameras, CameraType

from ipens_plugin.coordinates import dataset_to_training_poses, training_to_dataset_points
from ipens_plugin.dataset import DatasetFrames, load_dataset_frames


@dataclass
class FrameSurface:
    """What the field renders for one dataset frame, at `stride` (1 = original pixels)."""

    points_dataset: np.ndarray
    """[H, W, 3] float32 median-depth surface point of each pixel, dataset frame and units."""
    rgb: np.ndarray
    """[H, W, 3] uint8 rendered colour."""
    accumulation: np.ndarray
    """[H, W] float32 opacity along the ray."""
    masks: Optional[np.ndarray]
    """[H, W, N] float32 rendered mask score of each target, or None before lifting."""
    stride: int


class FieldViews:
    """Renders dataset frames with a pipeline's model (no gradients)."""

    def __init__(self, model: torch.nn.Module, data_dir: Path, transform_3x4: torch.Tensor, scale: float) -> None:
        self.model = model
        self.frames: DatasetFrames = load_dataset_frames(data_dir)
        self.transform_3x4 = transform_3x4.detach().cpu().double()
        self.scale = float(scale)
        c2w = dataset_to_training_poses(self.frames.c2w, self.transform_3x4.numpy(), self.scale)
        intrinsics = self.frames.intrinsics
        sizes = np.asarray(self.frames.sizes_wh)
        self.cameras = Cameras(
            camera_to_worlds=torch.from_numpy(c2w).float(),
            fx=torch.from_numpy(intrinsics[:, 0:1]).float(),
            fy=torch.from_numpy(intrinsics[:, 1:2]).float(),
            cx=torch.from_numpy(intrinsics[:, 2:3]).float(),
            cy=torch.from_numpy(intrinsics[:, 3:4]).float(),
            width=torch.from_numpy(sizes[:, 0:1]).long(),
            height=torch.from_numpy(sizes[:, 1:2]).long(),
            camera_type=CameraType.PERSPECTIVE,
        )

    def __len__(self) -> int:
        return len(self.frames)

    @torch.no_grad()
    def render(self, frame_index: int, stride: int = 1) -> FrameSurface:
        """Render dataset frame `frame_index`, every `stride`-th pixel in x and y."""
        camera = self.cameras[frame_index : frame_index + 1].to(self.model.device)
        if stride > 1:
            camera.rescale_output_resolution(1.0 / stride)
        bundle = camera.generate_rays(camera_indices=0, keep_shape=True)
        was_training = self.model.training
        self.model.eval()
        try:
            outputs = self.model.get_outputs_for_camera_ray_bundle(bundle)
        finally:
            self.model.train(was_training)
        depth = outputs["depth"]
        points_training = bundle.origins + bundle.directions * depth
        points = training_to_dataset_points(points_training.double().cpu(), self.transform_3x4, self.scale)
        masks = outputs.get("ipens_masks")
        return FrameSurface(
            points_dataset=points.float().numpy(),
            rgb=(outputs["rgb"].clamp(0, 1) * 255).round().byte().cpu().numpy(),
            accumulation=outputs["accumulation"][..., 0].float().cpu().numpy(),
            masks=None if masks is None else masks.float().cpu().numpy(),
            stride=stride,
        )

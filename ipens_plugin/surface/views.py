"""Rendering any frame of the dataset through the trained model, with results in the dataset frame.

The segmenters and the export need "what the field sees from camera k": colour, opacity
and the surface point of each pixel, and those points refined against the photos
(`depth_refinement.py`). Cameras are those of transforms.json (all frames, held-out ones
too), moved into the training frame once here; surface points come back in the dataset
frame. Masks are not rendered here: the export reads the grid at each point.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Callable, Dict, List, Optional, Tuple

import numpy as np
import torch
from nerfstudio.cameras.cameras import Cameras, CameraType
from nerfstudio.cameras.rays import RayBundle

from ipens_plugin.geometry.frames import dataset_to_training_points, dataset_to_training_poses, training_to_dataset_points
from ipens_plugin.formats.dataset import DatasetFrames, load_dataset_frames
from ipens_plugin.surface.refine import DepthRefinement, refine_frames
from ipens_plugin.geometry.cameras import project_points
from ipens_plugin.segmenters.frames import DatasetFrameSource
from ipens_plugin.surface.frame_surface import FrameSurface
from ipens_plugin.surface.render_cache import FrameRender, RenderCache, frame_key, refined_key


class FieldViews:
    """Renders dataset frames with a pipeline's model (no gradients)."""

    def __init__(
        self, model: torch.nn.Module, data_dir: Path, transform_3x4: torch.Tensor, scale: float,
        render_cache: Optional[RenderCache] = None, field_key: Optional[Callable[[], str]] = None,
    ) -> None:
        self.model = model
        self.render_cache = render_cache or RenderCache(None)
        self.field_key = field_key
        """Digest of the model's field weights, asked for at every render (training may have changed them)."""
        self.refined_reused = 0
        """Refined points read from the render cache instead of refined again (`refine_points`)."""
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
    def frame_outputs(
        self, frame_index: int, stride: int = 1, box_training: Optional[torch.Tensor] = None, masks: bool = False
    ) -> Tuple[RayBundle, Dict[str, torch.Tensor]]:
        """The ray bundle of dataset frame `frame_index` (every `stride`-th pixel) and the model's outputs
        for it: with `box_training` ([2, 3], training frame) also `box_depth` / `box_accumulation`, with
        `masks` also the grid's `ipens_masks`. The model's modes are restored afterwards."""
        camera = self.cameras[frame_index : frame_index + 1].to(self.model.device)
        if stride > 1:
            camera.rescale_output_resolution(1.0 / stride)
        bundle = camera.generate_rays(camera_indices=0, keep_shape=True)
        was_training = self.model.training
        self.model.eval()
        self.model.mask_outputs = masks
        self.model.surface_box = box_training
        try:
            outputs = self.model.get_outputs_for_camera_ray_bundle(bundle)
        finally:
            self.model.mask_outputs = True
            self.model.surface_box = None
            self.model.train(was_training)
        return bundle, outputs

    def frame_render(self, frame_index: int, stride: int = 1, box_training: Optional[torch.Tensor] = None) -> FrameRender:
        """Colour, depth and opacity of dataset frame `frame_index` every `stride`-th pixel, with the in-box
        depth and opacity of `box_training` ([2, 3], training frame; default the model's object box), from the
        render cache where this field already rendered it (at this stride, or at stride 1)."""
        box = self._box(box_training)
        field_key = self.field_key() if self.field_key is not None else None
        if field_key is not None:
            for source_stride in dict.fromkeys((stride, 1)):
                if stride % source_stride == 0:
                    cached = self.render_cache.load(field_key, self._frame_key(frame_index, source_stride, box))
                    if cached is not None:
                        return cached.every(stride)
        _, outputs = self.frame_outputs(frame_index, stride, torch.from_numpy(box).float().to(self.model.device))
        render = FrameRender(
            rgb=(outputs["rgb"].clamp(0, 1) * 255).round().byte().cpu().numpy(),
            depth=outputs["depth"][..., 0].float().cpu().numpy(),
            accumulation=outputs["accumulation"][..., 0].float().cpu().numpy(),
            box_depth=outputs["box_depth"][..., 0].float().cpu().numpy(),
            box_accumulation=outputs["box_accumulation"][..., 0].float().cpu().numpy(),
            box=box,
            stride=stride,
        )
        if field_key is not None:
            self.render_cache.save(field_key, self._frame_key(frame_index, stride, box), render)
        return render

    def _box(self, box_training: Optional[torch.Tensor]) -> np.ndarray:
        """[2, 3] the box whose in-box depth a render holds: `box_training`, or the model's object box."""
        return (self.model.object_aabb if box_training is None else box_training).detach().cpu().double().numpy()

    def _frame_key(self, frame_index: int, stride: int, box: np.ndarray) -> str:
        camera = self.cameras[frame_index]
        numbers = torch.cat([camera.camera_to_worlds.reshape(-1), camera.fx, camera.fy, camera.cx, camera.cy,
                             camera.width.float(), camera.height.float()]).numpy()
        return frame_key(numbers, stride, box)

    def render(self, frame_index: int, stride: int = 1, box_training: Optional[torch.Tensor] = None) -> FrameSurface:
        """Render dataset frame `frame_index`, every `stride`-th pixel in x and y.

        With `box_training` ([2, 3], training frame) depth and opacity are those of what the
        field puts inside that box (`box_depth.py`): thin organs get their own depth, not the
        wall's behind them.
        """
        frame = self.frame_render(frame_index, stride, box_training)
        in_box = box_training is not None
        depth = torch.from_numpy(frame.box_depth if in_box else frame.depth)[..., None]
        accumulation = frame.box_accumulation if in_box else frame.accumulation
        camera = self.cameras[frame_index : frame_index + 1]
        if frame.stride > 1:
            camera.rescale_output_resolution(1.0 / frame.stride)
        bundle = camera.generate_rays(camera_indices=0, keep_shape=True)
        origins = bundle.origins[:: frame.step, :: frame.step]
        directions = bundle.directions[:: frame.step, :: frame.step]
        points = training_to_dataset_points((origins + directions * depth).double(), self.transform_3x4, self.scale)
        points_dataset = points.float().numpy()
        _, z_depth = project_points(points_dataset, self.frames.c2w[frame_index], self.frames.intrinsics[frame_index])
        return FrameSurface(
            points_dataset=points_dataset,
            z_depth=z_depth.reshape(points_dataset.shape[:2]).astype(np.float32),
            rgb=frame.rgb,
            accumulation=accumulation,
            stride=stride,
        )

    def refine_points(
        self, points_per_frame: List[np.ndarray], pixels_per_frame: List[np.ndarray], occluder_z_depth: List[np.ndarray],
        stride: int, refinement: DepthRefinement, box_training: Optional[torch.Tensor] = None,
    ) -> List[np.ndarray]:
        """Every frame's surface points (dataset frame) slid along their rays to where the photos agree.

        The points are those `render(frame, stride, box_training)` put at `pixels_per_frame` (flat indices into that
        render, one per point); `occluder_z_depth` are the frames' `FrameSurface.occluder_z_depth` at `stride`.
        Points this field already refined at those pixels with these settings come from the render cache
        (`refined_reused` counts them); only the others are refined, and then cached.
        """
        field_key = self.field_key() if self.field_key is not None else None
        box = self._box(box_training)
        cached = []  # per frame: (key, cached pixels, their refined points, which requested pixels they hold)
        for frame, pixels in enumerate(pixels_per_frame):
            key = None
            if field_key is not None:
                key = refined_key(self._frame_key(frame, stride, box), box_training is not None, refinement)
            cached_pixels, cached_points = self.render_cache.load_refined(field_key, key)
            hit = np.isin(pixels, cached_pixels)
            self.refined_reused += int(hit.sum())
            cached.append((key, cached_pixels, cached_points, hit))
        photos = DatasetFrameSource(self.frames, cache_size=refinement.neighbour_count + 2)
        fresh = refine_frames(
            [points[~hit] for points, (_, _, _, hit) in zip(points_per_frame, cached)], self.frames.c2w,
            self.frames.intrinsics, photos.image, occluder_z_depth, stride, refinement,
        )
        out = []
        for points, pixels, (key, cached_pixels, cached_points, hit), new in zip(
            points_per_frame, pixels_per_frame, cached, fresh
        ):
            refined = np.empty((len(points), 3))
            refined[hit] = cached_points[np.searchsorted(cached_pixels, pixels[hit])]
            refined[~hit] = new
            if key is not None and (~hit).any():
                self.render_cache.save_refined(field_key, key, np.concatenate([cached_pixels, pixels[~hit]]),
                                               np.concatenate([cached_points, new]))
            out.append(refined)
        return out

    def in_box(self, points_dataset: np.ndarray, aabb_training: torch.Tensor) -> np.ndarray:
        """[...] bool: which dataset-frame points [..., 3] lie inside the training-frame box [2, 3]."""
        training = dataset_to_training_points(torch.from_numpy(np.asarray(points_dataset, np.float64)), self.transform_3x4, self.scale)
        aabb = aabb_training.detach().cpu().double()
        return ((training >= aabb[0]) & (training <= aabb[1])).all(dim=-1).numpy()

    def refine_surfaces(
        self, surfaces: List[FrameSurface], aabb_training: torch.Tensor, min_opacity: float, refinement: DepthRefinement
    ) -> List[FrameSurface]:
        """`surfaces` (one per frame, in order, rendered with `box_training=aabb_training`) with their opaque points
        inside the box refined along their rays."""
        chosen = [
            (s.accumulation >= min_opacity) & np.isfinite(s.points_dataset).all(axis=-1) & self.in_box(s.points_dataset, aabb_training)
            for s in surfaces
        ]
        refined = self.refine_points(
            [s.points_dataset[m].astype(np.float64) for s, m in zip(surfaces, chosen)],
            [np.flatnonzero(m) for m in chosen], [s.occluder_z_depth() for s in surfaces], surfaces[0].stride,
            refinement, aabb_training,
        )
        out = []
        for index, (surface, mask, points) in enumerate(zip(surfaces, chosen, refined)):
            points_dataset, z_depth = surface.points_dataset.copy(), surface.z_depth.copy()
            points_dataset[mask] = points
            z_depth[mask] = project_points(points, self.frames.c2w[index], self.frames.intrinsics[index])[1]
            out.append(replace(surface, points_dataset=points_dataset, z_depth=z_depth))
        return out

"""Per-instance points from the trained model: every opaque pixel's surface point, labelled by the grid.

Each frame is rendered; a pixel whose ray is opaque gives its median-depth surface point
(dataset frame and units) and its rendered colour. Its instance is the target whose
rendered mask M(r) / opacity, the weight-averaged grid score along the ray, is highest
and above the threshold; that score is exported with it. Points outside the mask grid's
box are left out (walls, floor), and one point is kept per `dedupe_voxel` cell.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable, List

import numpy as np
import torch
from tqdm import tqdm

from ipens_plugin.coordinates import dataset_to_training_points
from ipens_plugin.field_views import FieldViews
from ipens_plugin.lifting import assign_instances
from ipens_plugin.mask_grid import MaskGrid


@dataclass
class InstancePoints:
    """Exported points, dataset frame and units."""

    points: np.ndarray
    """[P, 3] float32."""
    colours: np.ndarray
    """[P, 3] uint8 rendered colour."""
    instance: np.ndarray
    """[P] int32 target id, 0 for none."""
    score: np.ndarray
    """[P] float32 mask score of the chosen (or best) target."""


def collect_instance_points(
    views: FieldViews,
    grid: MaskGrid,
    frame_indices: Iterable[int],
    stride: int = 2,
    min_opacity: float = 0.9,
    score_threshold: float = 0.0,
    dedupe_voxel: float = 0.05,
) -> InstancePoints:
    """Render `frame_indices` every `stride` pixels and label their surface points with the grid."""
    if grid.is_empty:
        raise ValueError("export: the model's mask grid is empty; run lifting first (ns-train with --pipeline.prompts)")
    target_ids = np.asarray([0] + grid.target_ids, dtype=np.int32)
    aabb = grid.aabb.detach().cpu().double()
    points: List[np.ndarray] = []
    colours: List[np.ndarray] = []
    instances: List[np.ndarray] = []
    scores: List[np.ndarray] = []
    for index in tqdm(list(frame_indices), desc="export: rendering frames"):
        surface = views.render(index, stride=stride)
        opaque = (surface.accumulation >= min_opacity) & np.isfinite(surface.points_dataset).all(axis=-1)
        frame_points = surface.points_dataset[opaque]
        training = dataset_to_training_points(
            torch.from_numpy(frame_points).double(), views.transform_3x4, views.scale
        )
        inside = ((training >= aabb[0]) & (training <= aabb[1])).all(dim=-1).numpy()
        masks = surface.masks[opaque][inside] / surface.accumulation[opaque][inside][:, None]
        channel, best = assign_instances(torch.from_numpy(masks), score_threshold)
        points.append(frame_points[inside])
        colours.append(surface.rgb[opaque][inside])
        instances.append(target_ids[channel.numpy()])
        scores.append(best.numpy().astype(np.float32))
    all_points = np.concatenate(points)
    keys = np.floor(all_points / dedupe_voxel).astype(np.int64)
    _, keep = np.unique(keys, axis=0, return_index=True)
    keep.sort()
    return InstancePoints(
        points=all_points[keep].astype(np.float32),
        colours=np.concatenate(colours)[keep],
        instance=np.concatenate(instances)[keep].astype(np.int32),
        score=np.concatenate(scores)[keep],
    )

"""The one place where points and poses cross between the dataset frame and nerfstudio's training frame.

nerfstudio's dataparser maps a dataset-frame point p (transforms.json, dataset units)
to the training frame as x = s * (R p + t), with `dataparser_transform` = [R | t] (3x4)
and `dataparser_scale` = s. Everything a user sees is in the dataset frame.
"""

from __future__ import annotations

import numpy as np
from torch import Tensor


def dataset_to_training_points(points_dataset: Tensor, transform_3x4: Tensor, scale: float) -> Tensor:
    """[..., 3] dataset-frame points -> training frame."""
    rotation, translation = transform_3x4[:, :3], transform_3x4[:, 3]
    return scale * (points_dataset @ rotation.T + translation)


def training_to_dataset_points(points_training: Tensor, transform_3x4: Tensor, scale: float) -> Tensor:
    """[..., 3] training-frame points -> dataset frame (inverse of `dataset_to_training_points`)."""
    rotation, translation = transform_3x4[:, :3], transform_3x4[:, 3]
    return (points_training / scale - translation) @ rotation


def dataset_to_training_poses(c2w_dataset: np.ndarray, transform_3x4: np.ndarray, scale: float) -> np.ndarray:
    """[F, 4, 4] or [F, 3, 4] camera-to-world (dataset frame) -> [F, 3, 4] in the training frame."""
    rotation, translation = transform_3x4[:, :3], transform_3x4[:, 3]
    out = np.empty((c2w_dataset.shape[0], 3, 4), dtype=np.float64)
    out[:, :, :3] = rotation @ c2w_dataset[:, :3, :3]
    out[:, :, 3] = scale * (c2w_dataset[:, :3, 3] @ rotation.T + translation)
    return out

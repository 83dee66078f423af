"""Voxel averaging: one point per occupied voxel, the mean of its points and of their values.

Trait pre-processing thins each organ's points to an even density (`traits/preprocess.py`), and
the weight-free segmenter thins its surface cloud, points with their photo colours
(`segmenters/weightfree/growth.py`). One function, so that both use the same cells
(floor(points / voxel_size) on each axis, in the points' own frame and units) and the same
output order (voxels sorted by that integer index, x first).
"""

from __future__ import annotations

from typing import Tuple

import numpy as np


def voxel_average(points: np.ndarray, voxel_size: float, *values: np.ndarray) -> Tuple[np.ndarray, ...]:
    """(mean point of each occupied voxel [M, 3], then the per-voxel mean of each of `values`), float64.

    points: [N, 3]; voxel_size: voxel edge in the points' units, > 0; values: per-point arrays
    [N] or [N, C] (colours, say), averaged over the same points as the positions.
    """
    if voxel_size <= 0:
        raise ValueError(f"voxel_size must be positive, got {voxel_size}")
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    keys = np.floor(points / voxel_size).astype(np.int64)
    _, inverse, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
    inverse = inverse.reshape(-1)
    means = []
    for array in (points, *values):
        array = np.asarray(array)
        if len(array) != len(points):
            raise ValueError(f"values have {len(array)} rows for {len(points)} points")
        sums = np.zeros((len(counts),) + array.shape[1:])
        np.add.at(sums, inverse, array)
        means.append(sums / counts.reshape((-1,) + (1,) * (array.ndim - 1)))
    return tuple(means)

"""Camera poses between nerfstudio's training frame and viser's viewer (OpenGL vs OpenCV, scaled).

Snapping the viewer to a dataset camera, and reading a viewer camera back as a pose, need
the training-frame OpenGL pose as a viser camera (position, orientation) and the reverse.
"""

from __future__ import annotations

from typing import Tuple

import numpy as np
import viser.transforms as vtf

VISER_SCALE = 10.0
"""nerfstudio's viewer draws the training frame scaled by this (VISER_NERFSTUDIO_SCALE_RATIO)."""


def viser_pose_from_c2w(c2w_training: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """(wxyz, position) of the viser camera that looks like the OpenGL training-frame pose `c2w_training`.

    viser cameras are OpenCV (looking down +z, y down): the OpenGL rotation is turned half a
    turn about its x axis, and positions are scaled by `VISER_SCALE`, as the viewer does.
    """
    c2w = np.asarray(c2w_training, dtype=np.float64)
    rotation = vtf.SO3.from_matrix(c2w[:3, :3]) @ vtf.SO3.from_x_radians(np.pi)
    return rotation.wxyz, c2w[:3, 3] * VISER_SCALE


def c2w_from_viser_pose(wxyz: np.ndarray, position: np.ndarray) -> np.ndarray:
    """[3, 4] OpenGL training-frame camera-to-world of a viser camera (inverse of `viser_pose_from_c2w`)."""
    rotation = (vtf.SO3(np.asarray(wxyz, dtype=np.float64)) @ vtf.SO3.from_x_radians(np.pi)).as_matrix()
    return np.concatenate([rotation, np.asarray(position, dtype=np.float64)[:, None] / VISER_SCALE], axis=1)

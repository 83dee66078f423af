"""The geometry of clicking in the 3D viewer: a click ray -> a surface point -> a key-frame pixel.

A click in the viser viewer arrives as a ray in nerfstudio's training frame. The model
renders that ray's depth, which gives the surface point under the click; the point goes
to the dataset frame (`ipens_plugin.coordinates`) and is projected into the key frame's
pinhole camera, so the prompt is stored as that frame's pixel (x right, y down, original
resolution), as CONTRACTS §2 wants. Snapping the view to a camera needs the inverse
direction: a training-frame camera pose as a viser camera (position, orientation, fov).

Pixel convention: pixel (i, j) covers [i, i+1) x [j, j+1); its centre is (i + 0.5, j + 0.5),
which is where nerfstudio casts the ray of that pixel. Cameras are OpenGL (x right, y up,
looking down -z), as in transforms.json.
"""

from __future__ import annotations

from typing import Tuple

import numpy as np
import viser.transforms as vtf

VISER_SCALE = 10.0
"""nerfstudio's viewer draws the training frame scaled by this (VISER_NERFSTUDIO_SCALE_RATIO)."""


def point_on_ray(origin: np.ndarray, direction: np.ndarray, depth: float) -> np.ndarray:
    """[3] point at `depth` along the ray; `direction` is normalised first (rendered depth is metric along it)."""
    direction = np.asarray(direction, dtype=np.float64)
    return np.asarray(origin, dtype=np.float64) + direction / np.linalg.norm(direction) * float(depth)


def project_points(
    points: np.ndarray, c2w: np.ndarray, intrinsics: np.ndarray
) -> Tuple[np.ndarray, np.ndarray]:
    """Project [N, 3] points into a pinhole camera.

    Args:
        points: [N, 3] in the camera's frame of reference (e.g. the dataset frame).
        c2w: [3, 4] or [4, 4] OpenGL camera-to-world in the same frame.
        intrinsics: fx, fy, cx, cy in pixels.

    Returns:
        pixels [N, 2] (x right, y down; pixel centres at +0.5) and depth [N] along the
        viewing axis (positive in front of the camera).
    """
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    c2w = np.asarray(c2w, dtype=np.float64)
    rotation, centre = c2w[:3, :3], c2w[:3, 3]
    local = (points - centre) @ rotation
    depth = -local[:, 2]
    fx, fy, cx, cy = (float(v) for v in intrinsics)
    with np.errstate(divide="ignore", invalid="ignore"):
        x = cx + fx * local[:, 0] / depth
        y = cy - fy * local[:, 1] / depth
    return np.stack([x, y], axis=-1), depth


def pixel_in_image(pixel: np.ndarray, size_wh: Tuple[int, int]) -> bool:
    """Whether (x, y) lies on the image (CONTRACTS §2 rejects a point outside it)."""
    x, y = (float(v) for v in pixel)
    return bool(np.isfinite(x) and np.isfinite(y) and 0 <= x < size_wh[0] and 0 <= y < size_wh[1])


def nearest_camera(c2w: np.ndarray, cameras_c2w: np.ndarray, angle_weight: float = 1.0) -> int:
    """Index of the camera in `cameras_c2w` [F, 3|4, 4] closest to the pose `c2w` [3|4, 4].

    The cost is the distance between centres, relative to the cameras' typical distance
    from their centroid (so the figure does not depend on units), plus `angle_weight`
    times (1 - cos) of the angle between viewing directions: on an orbit both matter.
    """
    cameras_c2w = np.asarray(cameras_c2w, dtype=np.float64)
    c2w = np.asarray(c2w, dtype=np.float64)
    centres = cameras_c2w[:, :3, 3]
    spread = np.median(np.linalg.norm(centres - centres.mean(axis=0), axis=1))
    spread = spread if spread > 0 else 1.0
    distance = np.linalg.norm(centres - c2w[:3, 3], axis=1) / spread
    forward = -cameras_c2w[:, :3, 2]
    cosine = forward @ (-c2w[:3, 2])
    return int(np.argmin(distance + angle_weight * (1.0 - cosine)))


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


def vertical_fov(fy: float, height_px: int) -> float:
    """Vertical field of view in radians of a pinhole camera (what viser's camera `fov` is)."""
    return float(2.0 * np.arctan(0.5 * height_px / fy))

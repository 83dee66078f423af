"""Pinhole cameras: project points to pixels, points along rays, the nearest camera to a pose.

A click in the viewer arrives as a ray; the surface point under it is projected into the
key frame's camera, so the prompt is stored as that frame's pixel (x right, y down,
original resolution), as docs/formats.md §2 wants. The export, the plant box and depth
refinement project with the same function. The viser side (viewer poses) is in
`ipens_plugin.viewer.viser_poses`.

Pixel convention: pixel (i, j) covers [i, i+1) x [j, j+1); its centre is (i + 0.5, j + 0.5),
which is where nerfstudio casts the ray of that pixel. Cameras are OpenGL (x right, y up,
looking down -z), as in transforms.json.
"""

from __future__ import annotations

from typing import Tuple

import numpy as np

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


def share_of_cameras_seeing(
    points: np.ndarray, c2w: np.ndarray, intrinsics: np.ndarray, sizes_wh: np.ndarray
) -> np.ndarray:
    """[N] share of the cameras (OpenGL c2w [F, 3|4, 4], fx fy cx cy [F, 4], sizes [F, 2] in pixels) in whose
    image each of `points` [N, 3] (same frame) falls, in front of the camera."""
    seen = np.zeros(len(np.asarray(points).reshape(-1, 3)), dtype=np.int64)
    for pose, camera, (width, height) in zip(c2w, intrinsics, np.asarray(sizes_wh).tolist()):
        pixels, depth = project_points(points, pose, camera)
        x, y = pixels[:, 0], pixels[:, 1]
        seen += (depth > 0) & (x >= 0) & (x < width) & (y >= 0) & (y < height)
    return seen / max(len(c2w), 1)


def pixel_in_image(pixel: np.ndarray, size_wh: Tuple[int, int]) -> bool:
    """Whether (x, y) lies on the image (docs/formats.md §2 rejects a point outside it)."""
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


def vertical_fov(fy: float, height_px: int) -> float:
    """Vertical field of view in radians of a pinhole camera (what viser's camera `fov` is)."""
    return float(2.0 * np.arctan(0.5 * height_px / fy))

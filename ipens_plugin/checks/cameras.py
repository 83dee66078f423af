"""The cameras of transforms.json: intrinsics, poses that are rotations, the orbit they cover, and clicks they see.

All in the dataset frame (camera-to-world, OpenGL: the camera looks down -z, y up) and in
pixels of the original images.
"""

from __future__ import annotations

from typing import Dict, List, Tuple

import numpy as np

from ipens_plugin.checks.problems import Problem, error, located, warning
from ipens_plugin.geometry.cameras import share_of_cameras_seeing
from ipens_plugin.segmenters.capture_order import FrameOrderError, capture_order
from ipens_plugin.formats.dataset import DatasetFrames
from ipens_plugin.formats.prompts import PromptSet

ROTATION_TOLERANCE = 1e-3
"""Largest |R^T R - I| entry of a pose's rotation part (8-decimal JSON gives ~1e-8)."""
MIN_ORBIT_GAP_WARNING_DEG = 30.0
"""An orbit gap wider than this, and than 3 mean spacings, leaves a side of the plant unseen."""
MIN_VIEW_SHARE = 0.9
"""A positive click's ray must pass through space seen by at least this share of the cameras: the share
that bounds the plant's box, and with it the mask grid (`geometry/boxes.py: common_view_box`)."""
RAY_SAMPLES = 96


def intrinsics_problems(frames: DatasetFrames) -> List[Problem]:
    """Focal lengths must be positive; a principal point off the image means intrinsics of another size."""
    problems = []
    meta = frames.root / "transforms.json"
    for index, ((fx, fy, cx, cy), (w, h)) in enumerate(zip(frames.intrinsics, frames.sizes_wh)):
        if fx <= 0 or fy <= 0 or w <= 0 or h <= 0:
            problems.append(error(located(meta, f"frames[{index}]"),
                                  f"fl_x, fl_y, w and h must be positive, got {fx:g}, {fy:g}, {w}, {h}"))
        elif not (0 <= cx <= w and 0 <= cy <= h):
            problems.append(warning(located(meta, f"frames[{index}]"),
                                    f"principal point ({cx:g}, {cy:g}) lies outside the {w}x{h} image: "
                                    "intrinsics of another resolution?"))
    return problems


def pose_problems(frames: DatasetFrames) -> List[Problem]:
    """Poses whose rotation part is not a rotation (scaled, sheared, mirrored) or whose last row is not 0 0 0 1,
    and frames sharing one pose."""
    meta = frames.root / "transforms.json"
    problems = []
    seen: Dict[Tuple[float, ...], int] = {}
    for index, c2w in enumerate(frames.c2w):
        where = located(meta, f"frames[{index}].transform_matrix")
        rotation = c2w[:3, :3]
        off = float(np.abs(rotation.T @ rotation - np.eye(3)).max())
        det = float(np.linalg.det(rotation))
        if off > ROTATION_TOLERANCE or det < 0:
            problems.append(error(where, f"the rotation part is not a rotation (max |R^T R - I| = {off:.3g}, "
                                         f"det = {det:.3g})"))
        if not np.allclose(c2w[3], [0.0, 0.0, 0.0, 1.0]):
            problems.append(error(where, f"the last row must be [0, 0, 0, 1], got {c2w[3].tolist()}"))
        key = tuple(np.round(c2w[:3].ravel(), 9))
        if key in seen:
            problems.append(warning(where, f"the same pose as frame {seen[key]} ({frames.file_paths[seen[key]]})"))
        else:
            seen[key] = index
    return problems


def look_at_point(c2w: np.ndarray) -> np.ndarray:
    """[3] the point nearest every camera's optical axis (least squares): the plant an orbit circles,
    even when the cameras cover only part of the circle."""
    axes = -c2w[:, :3, 2] / np.linalg.norm(c2w[:, :3, 2], axis=1, keepdims=True)
    projectors = np.eye(3)[None] - axes[:, :, None] * axes[:, None, :]
    lhs = projectors.sum(axis=0)
    rhs = np.einsum("fij,fj->i", projectors, c2w[:, :3, 3])
    return np.linalg.lstsq(lhs, rhs, rcond=None)[0]


def largest_orbit_gap(c2w: np.ndarray) -> Tuple[float, int, int]:
    """Widest angle (degrees) between azimuth-neighbouring camera centres around the orbit's axis, and the
    two frames bounding it.

    Azimuths are measured around the point the cameras look at, in the plane that best fits
    the camera centres, so a tilted or partial orbit is measured around its own axis.
    """
    centres = c2w[:, :3, 3]
    _, _, axes = np.linalg.svd(centres - centres.mean(axis=0), full_matrices=False)
    offsets = centres - look_at_point(c2w)
    angles = np.degrees(np.arctan2(offsets @ axes[1], offsets @ axes[0])) % 360.0
    order = np.argsort(angles)
    gaps = np.diff(np.concatenate([angles[order], [angles[order[0]] + 360.0]]))
    k = int(np.argmax(gaps))
    return float(gaps[k]), int(order[k]), int(order[(k + 1) % len(order)])


def orbit_problems(frames: DatasetFrames) -> List[Problem]:
    """A warning when the cameras leave part of the 360 degree orbit out (the largest gap named)."""
    if len(frames) < 3:
        return []
    singular = np.linalg.svd(frames.c2w[:, :3, 3] - frames.c2w[:, :3, 3].mean(axis=0), compute_uv=False)
    if singular[1] <= 1e-9 * max(singular[0], 1e-12):
        return []  # centres on a line: no orbit to measure
    gap, a, b = largest_orbit_gap(frames.c2w)
    if gap <= max(MIN_ORBIT_GAP_WARNING_DEG, 3.0 * 360.0 / len(frames)):
        return []
    return [warning(located(frames.root / "transforms.json", "frames"),
                    f"the cameras leave a {gap:.0f} degree gap in the orbit, between frames {a} "
                    f"({frames.file_paths[a]}) and {b} ({frames.file_paths[b]}): that side of the plant is unseen")]


def view_share_along_ray(frames: DatasetFrames, frame_index: int, pixel_px: np.ndarray) -> float:
    """Largest share of the cameras that see a point on the ray through `pixel_px` of frame `frame_index`.

    The ray is sampled from the camera out to twice its distance from the orbit's centre.
    """
    c2w = frames.c2w[frame_index]
    fx, fy, cx, cy = frames.intrinsics[frame_index]
    x, y = float(pixel_px[0]), float(pixel_px[1])
    direction = c2w[:3, :3] @ np.array([(x - cx) / fx, -(y - cy) / fy, -1.0])
    direction /= np.linalg.norm(direction)
    origin = c2w[:3, 3]
    reach = 2.0 * float(np.linalg.norm(origin - frames.c2w[:, :3, 3].mean(axis=0))) or 1.0
    points = origin + np.linspace(reach / RAY_SAMPLES, reach, RAY_SAMPLES)[:, None] * direction
    return float(share_of_cameras_seeing(points, frames.c2w, frames.intrinsics, np.asarray(frames.sizes_wh)).max())


def click_problems(frames: DatasetFrames, prompts: PromptSet, prompts_where: str) -> List[Problem]:
    """Warn about positive clicks (and box centres) whose ray meets nothing most cameras see: a click on the
    background, or on a frame whose pose is wrong."""
    problems = []
    for position, target in enumerate(prompts.targets):
        for k, prompt in enumerate(target.prompts):
            pixels = [(f"points[{i}]", p) for i, p in enumerate(prompt.points_px) if prompt.point_labels[i] == 1]
            if prompt.box_px is not None:
                x0, y0, x1, y1 = prompt.box_px
                pixels.append(("box", np.array([(x0 + x1) / 2, (y0 + y1) / 2])))
            for name, pixel in pixels:
                share = view_share_along_ray(frames, prompt.frame_index, pixel)
                if share < MIN_VIEW_SHARE:
                    problems.append(warning(
                        f"{prompts_where}: targets[{position}].prompts[{k}].{name}",
                        f"target {target.id}: the ray of pixel ({pixel[0]:g}, {pixel[1]:g}) on frame "
                        f"{prompt.frame_index} meets nothing more than {share:.0%} of the cameras see "
                        f"(the plant's box is what {MIN_VIEW_SHARE:.0%} see): a click on the background?",
                    ))
    return problems


def capture_order_problems(frames: DatasetFrames) -> List[Problem]:
    """An error when the frames, in the capture order SAM2 would track them in, make the camera jump
    (segmenters/capture_order.py): found here, before training, rather than after it."""
    try:
        capture_order(frames.file_paths, frames.c2w[:, :3, 3])
    except FrameOrderError as err:
        return [error(located(frames.root / "transforms.json", "frames"), str(err))]
    return []

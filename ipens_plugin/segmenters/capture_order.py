"""The order the frames were captured in, and whether the cameras close the loop (pure).

A video segmenter (SAM2) treats a frame's index as time: its memory reads the frames
just before the current one. transforms.json lists frames in whatever order the tool that
wrote it chose. The capture order is taken from the numbers in the file names when every
name has one (frame counters and timestamps such as `IMG_20240611_101502.jpg` both sort
right, compared as numbers), else it is the transforms.json order. Either way the camera
path in that order must be continuous: no step between neighbouring frames far above the
usual distance from a camera to its nearest other camera. Otherwise the order cannot be
time, and `FrameOrderError` says so. On a 360° orbit the last camera is next to the
first: the loop is closed and tracking may run across that seam.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import List, Optional, Sequence, Tuple, Union

import numpy as np

MAX_STEP_RATIO = 3.0
"""A step between neighbouring frames longer than this many usual steps (`camera_path_breaks`) breaks the path."""

NameKey = Tuple[Union[str, int], ...]


class FrameOrderError(ValueError):
    """The frames cannot be put in capture order (the camera path is not continuous)."""


@dataclass(frozen=True)
class CaptureOrder:
    """Dataset frame indices in capture order, and where that order came from."""

    frames: Tuple[int, ...]
    """Dataset frame index (transforms.json position) at each capture position."""
    source: str
    """"file names" (sorted by their numbers) or "transforms.json" (its own order)."""
    closed_loop: bool
    """The last camera is as near the first as neighbouring cameras are to each other (a full orbit)."""


def name_key(file_path: str) -> Optional[NameKey]:
    """`file_path` as alternating text and numbers (natural sort), or None when it holds no number."""
    parts = re.split(r"(\d+)", file_path)
    if len(parts) < 3:
        return None
    return tuple(int(part) if k % 2 else part for k, part in enumerate(parts))


def order_by_names(file_paths: Sequence[str]) -> Optional[List[int]]:
    """Frame indices sorted by the numbers in their names, or None unless every name has one and they differ."""
    keys = [name_key(path) for path in file_paths]
    if any(key is None for key in keys) or len(set(keys)) < len(keys):
        return None
    return sorted(range(len(file_paths)), key=lambda index: keys[index])


def camera_path_breaks(centres: np.ndarray, max_step_ratio: float = MAX_STEP_RATIO) -> Tuple[List[int], bool]:
    """Where a path of camera centres [F, 3] (in its order) jumps, and whether it closes the loop.

    The usual step is the median distance from a camera to its nearest other camera, which
    does not depend on the order (a shuffled orbit has long steps, its cameras still have
    near neighbours). Returns the positions i whose step to i + 1 is over `max_step_ratio`
    usual steps, and whether the step from the last camera back to the first is not.
    Repeated poses are left out of the usual step; a path of fewer than three cameras, or
    of one repeated pose, has no breaks and no loop.
    """
    centres = np.asarray(centres, dtype=np.float64).reshape(-1, 3)
    if len(centres) < 3:
        return [], False
    distances = np.linalg.norm(centres[:, None] - centres[None], axis=-1)
    distances[distances == 0] = np.inf
    nearest = distances.min(axis=1)
    if not np.isfinite(nearest).any():
        return [], False
    limit = max_step_ratio * float(np.median(nearest[np.isfinite(nearest)]))
    steps = np.linalg.norm(np.diff(centres, axis=0), axis=1)
    breaks = [int(i) for i in np.flatnonzero(steps > limit)]
    closing = float(np.linalg.norm(centres[0] - centres[-1]))
    return breaks, closing <= limit


def capture_order(
    file_paths: Sequence[str], camera_centres: Optional[np.ndarray], max_step_ratio: float = MAX_STEP_RATIO
) -> CaptureOrder:
    """The capture order of a dataset's frames (module docstring), checked against its camera path.

    Args:
        file_paths: `file_path` of every frame, in transforms.json order.
        camera_centres: [F, 3] camera centres in the dataset frame, transforms.json order;
            None when the frames have no poses (the order is then not checked, the loop not closed).
        max_step_ratio: a step over this many times the median step breaks the path.
    """
    by_names = order_by_names(file_paths)
    frames = by_names if by_names is not None else list(range(len(file_paths)))
    source = "file names" if by_names is not None else "transforms.json"
    if camera_centres is None:
        return CaptureOrder(tuple(frames), source, closed_loop=False)
    breaks, closed = camera_path_breaks(np.asarray(camera_centres)[frames], max_step_ratio)
    if breaks:
        shown = ", ".join(f"{file_paths[frames[i]]} -> {file_paths[frames[i + 1]]}" for i in breaks[:3])
        how = (
            "sorted by the numbers in their file names"
            if by_names is not None
            else "in transforms.json order (their file names carry no frame numbers to sort by)"
        )
        raise FrameOrderError(
            f"frame order: with the frames {how}, the camera jumps more than {max_step_ratio:g}x the usual step "
            f"{len(breaks)} time(s) ({shown}), so this is not the capture order SAM2 needs (it treats frame order "
            "as time). Name the images in capture order (frame_00000, frame_00001, ...) or, if this order is right, "
            "pass --pipeline.sam2.frame-order dataset"
        )
    return CaptureOrder(tuple(frames), source, closed_loop=closed)

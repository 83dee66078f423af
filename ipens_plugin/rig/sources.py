"""What an opened input of the rig is: its frames, its rate, and a recording's factory intrinsics.

Its own module so that the readers (`frames` for video and image folders, `realsense` for
recordings) share these types without importing each other.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterator, List, Optional

import numpy as np

BAG_SUFFIXES = (".bag", ".db3")
"""RealSense recordings: ROS1 .bag (librealsense < 2.56) and ROS2 .db3 (2.56+)."""


@dataclass
class RawFrame:
    """One decoded frame of a source."""

    index: int
    """0-based position in the source."""
    time_s: Optional[float]
    """Seconds since the first frame; None for an image folder without a known rate."""
    bgr: np.ndarray
    """[H, W, 3] uint8, OpenCV channel order."""
    depth_m: Optional[np.ndarray] = None
    """[H, W] float32 metres, aligned to the colour image; 0 = no depth. Only from a .bag."""


@dataclass
class ColourIntrinsics:
    """Factory intrinsics of the colour stream of a .bag, in pixels of the colour image."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    model: str
    coeffs: List[float]


@dataclass
class CaptureSource:
    """An opened input: what it is, its rate if known, and a way to iterate its frames once."""

    kind: str
    """"bag", "video" or "images"."""
    path: Path
    fps: Optional[float]
    n_frames: Optional[int]
    frames: Callable[[], Iterator[RawFrame]] = field(repr=False)
    intrinsics: Optional[ColourIntrinsics] = None
    has_depth: bool = False

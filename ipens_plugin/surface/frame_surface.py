"""One rendered frame as arrays: surface points, depth, colour and opacity of every pixel.

Kept apart from `views.py` (which renders it through nerfstudio) so that the pure steps
that consume it (depth refinement, the weight-free growth) import no nerfstudio.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

OCCLUDER_OPACITY = 0.5
"""A pixel at least this opaque hides what lies behind its rendered depth (for depth refinement)."""


@dataclass
class FrameSurface:
    """What the field renders for one dataset frame, at `stride` (1 = original pixels); no masks."""

    points_dataset: np.ndarray
    """[H, W, 3] float32 median-depth surface point of each pixel, dataset frame and units (of the
    samples inside the box when rendered with one)."""
    z_depth: np.ndarray
    """[H, W] float32 depth of that point along the camera's viewing axis, dataset units."""
    rgb: np.ndarray
    """[H, W, 3] uint8 rendered colour."""
    accumulation: np.ndarray
    """[H, W] float32 opacity along the ray (inside the box when rendered with one)."""
    stride: int

    def occluder_z_depth(self) -> np.ndarray:
        """[H, W] z-depth where the render is opaque enough to hide what lies behind it, inf elsewhere."""
        solid = (self.accumulation >= OCCLUDER_OPACITY) & np.isfinite(self.z_depth)
        return np.where(solid, self.z_depth, np.inf).astype(np.float32)

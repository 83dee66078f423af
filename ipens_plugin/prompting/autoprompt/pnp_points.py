"""The paper's "positive-negative-positive" prompt points for one detected instance.

For an instance mask (image pixels, x right, y down) this yields, in this order:
1. the centre point (positive): the centroid of the instance polygon (its largest outer
   contour) when that lies inside the polygon and the mask, else the maximum of the mask's
   distance transform (the point deepest inside), so it is always a true positive;
2. five negative points "around the target": on five rays from the centre at 90° (straight
   up), 162°, 234°, 306° and 18° (72° apart, image angles measured from +x towards -y), each
   placed `margin` pixels beyond the farthest mask pixel along its ray, i.e. just outside
   the instance polygon, so they are true negatives that fence the instance in. The margin
   is max(3 px, 5% of the box diagonal). A ray whose point would leave the image is
   clamped to the border and dropped if the clamped point is not outside the instance;
3. positive grid points: offsets around the centre kept only if `cv2.pointPolygonTest`
   says they lie strictly inside the polygon (and the mask, since the outer contour does
   not see holes).

The grid, "grid size 3 and radius 1", two readings (`grid_mode`):
- "literal", as the paper's text describes it: along each axis the offsets run from -radius
  to radius in steps of the grid size, i.e. `range(-1, 2, 3)` = [-1] only. That yields at
  most two points, (cx - 1, cy) and (cx, cy - 1), each one pixel from the centre: almost
  duplicates of the centre click, which do not add any information for the segmenter.
- "scaled" (the default): a full grid of (2·radius + 1)² cells, i.e. a 3 x 3 grid for
  radius 1, centre excluded, with the cell spacing scaled to the instance: spacing =
  max(grid_size, min(box width, box height) / (2·radius + 2)), so the grid spans the middle
  half of the box's shorter side. For a compact instance all 8 points survive; for a thin
  or diagonal leaf the polygon test keeps those on the leaf.
Points are integer pixel positions (column, row) of mask pixels.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import List, Literal, Optional, Tuple

import cv2
import numpy as np

GridMode = Literal["scaled", "literal"]

NEGATIVE_ANGLES_DEG = (90.0, 162.0, 234.0, 306.0, 18.0)
"""Directions of the five negative rays: 72° apart starting straight up (image y down)."""


@dataclass(frozen=True)
class PnpPoints:
    """Prompt points of one instance, pixels (x right, y down)."""

    points_px: np.ndarray
    """[K, 2] centre, then negatives, then grid positives."""
    labels: np.ndarray
    """[K] 1 positive, 0 negative."""
    box_px: Tuple[float, float, float, float]


def instance_polygon(mask: np.ndarray) -> Optional[np.ndarray]:
    """The largest outer contour of `mask` as [N, 1, 2] int32 (x, y), or None for an empty mask."""
    contours, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    if not contours:
        return None
    return max(contours, key=cv2.contourArea)


def _inside(polygon: np.ndarray, mask: np.ndarray, x: int, y: int) -> bool:
    h, w = mask.shape
    if not (0 <= x < w and 0 <= y < h) or not mask[y, x]:
        return False
    return cv2.pointPolygonTest(polygon, (float(x), float(y)), False) > 0


def centre_point(mask: np.ndarray, polygon: np.ndarray) -> Tuple[int, int]:
    """A positive centre: the polygon centroid if it is inside, else the deepest mask pixel."""
    m = cv2.moments(polygon)
    if m["m00"] > 0:
        x, y = int(round(m["m10"] / m["m00"])), int(round(m["m01"] / m["m00"]))
        if _inside(polygon, mask, x, y):
            return x, y
    dist = cv2.distanceTransform(np.pad(mask.astype(np.uint8), 1), cv2.DIST_L2, 5)[1:-1, 1:-1]
    y, x = np.unravel_index(int(np.argmax(dist)), dist.shape)
    return int(x), int(y)


def negative_points(
    mask: np.ndarray, polygon: np.ndarray, centre: Tuple[int, int], margin_px: float
) -> List[Tuple[int, int]]:
    """Up to five points just outside the instance, on rays from `centre` (see module doc)."""
    h, w = mask.shape
    cx, cy = centre
    reach = np.arange(0, int(np.hypot(w, h)) + 1, dtype=np.float64)
    points = []
    for angle in NEGATIVE_ANGLES_DEG:
        dx, dy = np.cos(np.radians(angle)), -np.sin(np.radians(angle))
        xs = np.round(cx + reach * dx).astype(np.int64)
        ys = np.round(cy + reach * dy).astype(np.int64)
        in_image = (xs >= 0) & (xs < w) & (ys >= 0) & (ys < h)
        on_mask = np.zeros_like(in_image)
        on_mask[in_image] = mask[ys[in_image], xs[in_image]]
        farthest = float(reach[np.flatnonzero(on_mask)].max()) if on_mask.any() else 0.0
        t = farthest + margin_px
        x = int(np.clip(round(cx + t * dx), 0, w - 1))
        y = int(np.clip(round(cy + t * dy), 0, h - 1))
        if mask[y, x] or cv2.pointPolygonTest(polygon, (float(x), float(y)), False) >= 0:
            continue
        points.append((x, y))
    return points


def grid_offsets(
    grid_size: int, radius: int, mode: GridMode, box_wh: Tuple[float, float]
) -> List[Tuple[int, int]]:
    """Offsets (dx, dy) of the positive grid around the centre, centre excluded."""
    if mode == "literal":
        steps = [d for d in range(-radius, radius + 1, grid_size) if d != 0]
        return [(d, 0) for d in steps] + [(0, d) for d in steps]
    spacing = max(float(grid_size), min(box_wh) / (2 * radius + 2))
    return [
        (int(round(i * spacing)), int(round(j * spacing)))
        for j in range(-radius, radius + 1)
        for i in range(-radius, radius + 1)
        if (i, j) != (0, 0)
    ]


def pnp_points(
    mask: np.ndarray,
    box_px: Tuple[float, float, float, float],
    grid_size: int = 3,
    radius: int = 1,
    grid_mode: GridMode = "scaled",
) -> Optional[PnpPoints]:
    """Positive-negative-positive prompts of one instance, or None for an empty mask."""
    mask = np.asarray(mask, dtype=bool)
    polygon = instance_polygon(mask)
    if polygon is None:
        return None
    cx, cy = centre_point(mask, polygon)
    x0, y0, x1, y1 = box_px
    margin = max(3.0, 0.05 * float(np.hypot(x1 - x0, y1 - y0)))
    negatives = negative_points(mask, polygon, (cx, cy), margin)
    positives = [
        (cx + dx, cy + dy)
        for dx, dy in grid_offsets(grid_size, radius, grid_mode, (x1 - x0, y1 - y0))
        if _inside(polygon, mask, cx + dx, cy + dy)
    ]
    points = [(cx, cy)] + negatives + positives
    labels = [1] + [0] * len(negatives) + [1] * len(positives)
    return PnpPoints(
        points_px=np.asarray(points, dtype=np.float32).reshape(-1, 2),
        labels=np.asarray(labels, dtype=np.int64),
        box_px=(float(x0), float(y0), float(x1), float(y1)),
    )

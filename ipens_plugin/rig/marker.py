"""Metric scale from an ArUco marker of known side length, seen in several posed key frames.

Each corner of each marker is triangulated (linear DLT over all views that see it, on
undistorted normalised coordinates); the marker's side in SfM units is the mean of its four
triangulated edges, and the scale is the known side over the median of those over markers.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Dict, List, Optional, Sequence, Tuple

import cv2
import numpy as np

from ipens_plugin.rig.errors import RigError


@dataclass
class MarkerScale:
    scale: float
    """Known side / triangulated side, i.e. output units per SfM unit."""
    n_markers: int
    n_views: int


def detect_markers(bgr: np.ndarray, dictionary: str, marker_id: Optional[int]) -> Dict[int, np.ndarray]:
    """ArUco markers of `dictionary` (e.g. "DICT_4X4_50") in an image: id -> [4, 2] corner pixels (x right, y down)."""
    if not hasattr(cv2.aruco, dictionary):
        raise RigError(f"unknown ArUco dictionary {dictionary} (e.g. DICT_4X4_50, DICT_5X5_100, DICT_6X6_250)")
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX  # sub-pixel corners: the scale is only as good as they are
    detector = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, dictionary)), params)
    grey = cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY)
    corners, ids, _ = detector.detectMarkers(grey)
    found = {}
    if ids is not None:
        for c, i in zip(corners, ids.ravel()):
            if marker_id is None or int(i) == marker_id:
                found[int(i)] = c.reshape(4, 2).astype(np.float64)
    return found


def triangulate(w2c: Sequence[np.ndarray], xy_norm: Sequence[np.ndarray]) -> np.ndarray:
    """Linear triangulation of one point from >= 2 views: [3, 4] world-to-camera and normalised (x/z, y/z) coordinates."""
    rows = []
    for p, (x, y) in zip(w2c, xy_norm):
        rows.append(x * p[2] - p[0])
        rows.append(y * p[2] - p[1])
    _, _, vt = np.linalg.svd(np.asarray(rows))
    h = vt[-1]
    return h[:3] / h[3]


def marker_scale(
    detections: List[Dict[int, np.ndarray]],
    w2c_cv: np.ndarray,
    k_matrix: np.ndarray,
    dist: np.ndarray,
    side: float,
    min_views: int = 2,
) -> MarkerScale:
    """Scale from per-frame detections (aligned with `w2c_cv` [N, 3, 4], OpenCV axes) of markers with side `side`."""
    by_marker: Dict[int, List[Tuple[int, np.ndarray]]] = {}
    for f, found in enumerate(detections):
        for mid, corners in found.items():
            norm = cv2.undistortPoints(corners.reshape(-1, 1, 2), k_matrix, dist).reshape(4, 2)
            by_marker.setdefault(mid, []).append((f, norm))
    sides = []
    views = 0
    for mid, obs in by_marker.items():
        if len(obs) < min_views:
            continue
        views += len(obs)
        corners3d = np.stack(
            [triangulate([w2c_cv[f] for f, _ in obs], [n[c] for _, n in obs]) for c in range(4)]
        )
        edges = np.linalg.norm(corners3d - np.roll(corners3d, -1, axis=0), axis=1)
        sides.append(float(edges.mean()))
    if not sides:
        raise RigError(f"marker scale: no marker was found in {min_views} or more registered key frames")
    return MarkerScale(scale=side / float(np.median(sides)), n_markers=len(sides), n_views=views)

"""Pre-processing of one organ's points: drop non-finite points, voxel down-sampling, statistical denoising.

Sizes are physical. The paper's "voxel size 0.01" is in its own units; here each organ rule has a
default voxel edge in centimetres, converted to the dataset's units (`units_per_cm`):

| rule     | voxel edge | why                                                                   |
|----------|-----------:|-----------------------------------------------------------------------|
| grain    | 0.03 cm    | a 7 x 3 x 2 mm rice grain keeps ~10 voxels across its thickness       |
| panicle  | 0.05 cm    | resolves single grains and spikelets                                   |
| leaf     | 0.08 cm    | ~12 samples across a 1 cm rice blade, ~3000 points on a 25 cm leaf    |
| stem     | 0.10 cm    | ~12 samples around a 4 mm culm                                        |
| other    | 0.05 cm    |                                                                       |

Statistical denoising flags points whose mean distance to their `k` nearest neighbours exceeds the
cloud's mean by more than `std_ratio` standard deviations (k = 16, ratio 3) and drops those of them
that are detached from the rest (more than 2.5 median spacings from any kept point): floaters go,
a leaf's sparse pointed tip stays.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Dict, Optional, Tuple

import numpy as np
from scipy.spatial import cKDTree

from ipens_plugin.geometry.units import units_per_cm
from ipens_plugin.geometry.voxels import voxel_average

VOXEL_CM: Dict[str, float] = {"grain": 0.03, "panicle": 0.05, "leaf": 0.08, "stem": 0.10, "other": 0.05}
"""Default voxel edge per organ rule, in centimetres (see the module docstring)."""


@dataclass(frozen=True)
class PreprocessConfig:
    """Sizes in dataset units."""

    voxel_size: float
    """Voxel edge for down-sampling; 0 keeps every point."""
    sor_neighbours: int = 16
    sor_std_ratio: float = 3.0
    detach_spacings: float = 2.5


def config_for(rule: str, units: str, voxel_cm: Optional[float] = None) -> Tuple[PreprocessConfig, Optional[str]]:
    """The default pre-processing of an organ rule in the given units (voxel_cm overrides the table)."""
    factor, note = units_per_cm(units)
    edge_cm = VOXEL_CM.get(rule, VOXEL_CM["other"]) if voxel_cm is None else voxel_cm
    return PreprocessConfig(voxel_size=edge_cm * factor), note


def finite_points(points: np.ndarray) -> Tuple[np.ndarray, int]:
    """Rows of `points` [N, 3] with no NaN/inf, and how many were dropped."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    keep = np.all(np.isfinite(points), axis=1)
    return points[keep], int((~keep).sum())


def voxel_downsample(points: np.ndarray, voxel_size: float) -> np.ndarray:
    """One point per occupied voxel (the centroid of its points); [M, 3], M <= N. Voxel size 0 keeps every point."""
    if voxel_size <= 0 or len(points) == 0:
        return points.copy()
    return voxel_average(points, voxel_size)[0]


def statistical_outlier_removal(points: np.ndarray, k: int = 16, std_ratio: float = 3.0) -> np.ndarray:
    """Boolean mask of the points kept: mean k-NN distance <= mean + std_ratio * std over the cloud."""
    n = len(points)
    if n <= k + 1:
        return np.ones(n, dtype=bool)
    dist, _ = cKDTree(points).query(points, k=k + 1)
    mean_d = dist[:, 1:].mean(axis=1)
    return mean_d <= mean_d.mean() + std_ratio * mean_d.std()


def preprocess(points: np.ndarray, config: PreprocessConfig) -> np.ndarray:
    """Voxel down-sample then denoise finite points [N, 3] -> [M, 3].

    A point flagged by the statistical filter is dropped only if it is also detached (farther than
    `detach_spacings` x the median spacing from every kept point): a leaf's pointed tip has sparse
    neighbourhoods too, but it hangs on to the blade, while a floater does not.
    """
    down = voxel_downsample(points, config.voxel_size)
    keep = statistical_outlier_removal(down, config.sor_neighbours, config.sor_std_ratio)
    if keep.all() or not keep.any():
        return down[keep] if keep.any() else down
    step = mean_spacing(down[keep])
    d, _ = cKDTree(down[keep]).query(down[~keep], k=1)
    flagged = np.flatnonzero(~keep)
    keep[flagged[d <= config.detach_spacings * step]] = True
    return down[keep]


def mean_spacing(points: np.ndarray) -> float:
    """Median nearest-neighbour distance: the sampling step that alpha and band sizes scale with."""
    if len(points) < 2:
        return 0.0
    d, _ = cKDTree(points).query(points, k=2)
    return float(np.median(d[:, 1]))


def _neighbourhood_frames(pts: np.ndarray, k: int) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Each point's k nearest neighbours about their centroid [N, k, 3], the centroid [N, 3], PCA axes [N, 3, 3].

    The axes are the columns of the last two dimensions, by ascending variance (column 0: the normal).
    """
    _, idx = cKDTree(pts).query(pts, k=k)
    neighbours = pts[idx]
    centroid = neighbours.mean(axis=1)
    centred = neighbours - centroid[:, None, :]
    _, evecs = np.linalg.eigh(np.einsum("nki,nkj->nij", centred, centred))
    return centred, centroid, evecs


def project_to_local_planes(points: np.ndarray, k: int = 40, iterations: int = 2) -> np.ndarray:
    """Move each point onto the least-squares plane of its k nearest neighbours (moving least squares, degree 1).

    For sheets (leaves): jitter along the surface normal would crumple the mesh and inflate its
    area; the plane fit over k = 40 neighbours (a ~3 mm disc at the leaf's sampling) removes it while
    keeping bends whose radius is well above the disc.
    """
    pts = np.asarray(points, dtype=np.float64)
    k = min(k, len(pts))
    if k < 4:
        return pts.copy()
    for _ in range(iterations):
        _, centroid, evecs = _neighbourhood_frames(pts, k)
        normal = evecs[:, :, 0]
        offset = np.einsum("ni,ni->n", pts - centroid, normal)
        pts = pts - offset[:, None] * normal
    return pts


def project_to_local_quadrics(points: np.ndarray, k: int = 40, iterations: int = 1,
                              max_move: Optional[float] = None) -> np.ndarray:
    """Move each point onto the least-squares quadric height field of its k nearest neighbours (MLS, degree 2).

    For solids: a plane fit over a curved patch sits inside the surface (by about r^2 / 2R for a
    patch of radius r on a surface of radius R), so plane projection shrinks a grain or spike; the
    quadric h = c0 + c1 x + c2 y + c3 x^2 + c4 xy + c5 y^2 in the patch's PCA frame follows the
    curvature and removes only the scatter across the surface.

    max_move: no point ends further than this from where it started. Where the patch spans more of the
    surface than a height field can follow (a blade rolled tighter than the patch, whose far side falls
    into it), the fit pulls points across the roll by far more than the noise that smoothing removes.
    """
    original = pts = np.asarray(points, dtype=np.float64)
    k = min(k, len(pts))
    if k < 10:
        return pts.copy()
    for _ in range(iterations):
        centred, centroid, evecs = _neighbourhood_frames(pts, k)
        frame = np.transpose(evecs[:, :, ::-1], (0, 2, 1))  # rows: t1, t2, normal
        # batched matmul, not einsum: the whole smoothing 1.6-1.8x faster on 3000 points, the same to 1e-14
        local = centred @ frame.transpose(0, 2, 1)
        x, y, h = local[..., 0], local[..., 1], local[..., 2]
        design = np.stack([np.ones_like(x), x, y, x * x, x * y, y * y], axis=-1)
        gram = design.transpose(0, 2, 1) @ design + 1e-12 * np.eye(6)
        coef = np.linalg.solve(gram, design.transpose(0, 2, 1) @ h[..., None])[..., 0]
        own = (frame @ (pts - centroid)[..., None])[..., 0]
        ox, oy = own[:, 0], own[:, 1]
        own_design = np.stack([np.ones_like(ox), ox, oy, ox * ox, ox * oy, oy * oy], axis=-1)
        height = np.einsum("ni,ni->n", own_design, coef)
        pts = centroid + ox[:, None] * frame[:, 0] + oy[:, None] * frame[:, 1] + height[:, None] * frame[:, 2]
        if max_move is not None:
            move = pts - original
            length = np.linalg.norm(move, axis=1, keepdims=True)
            pts = original + move * np.minimum(1.0, max_move / np.maximum(length, 1e-300))
    return pts

"""Volumes of grains and panicles.

Two figures:
- `volume_voxels`: the paper's V = n * s^3 (n points after down-sampling at voxel edge s). For a
  surface cloud it counts a shell one voxel thick, so it scales with area * s, not with volume; it
  is reported only to compare with the paper.
- `volume`: the volume of a closed solid, the 3D alpha complex of the points. Delaunay tetrahedra
  whose circumradius is below alpha are kept; their union is a solid bounded by a closed
  triangle surface (each boundary face belongs to exactly one kept tetrahedron), and its volume is
  the sum of the kept tetrahedra, exact for that solid. Alpha is chosen per organ: the smallest
  value on a geometric ladder at which the solid covers the points and its volume has stopped
  growing (a plateau). For a convex grain the interior tetrahedra's circumspheres are bounded by the
  grain's half-thickness, so the plateau starts there; a loose cluster of grains reaches a first
  plateau with each grain solid before the gaps between them fill.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np
from scipy.spatial import ConvexHull, Delaunay, QhullError


class TraitError(ValueError):
    """Input on which a trait has no meaningful value; the message becomes the row's `note`."""


def volume_voxels(n_points: int, voxel_size: float) -> float:
    """The paper's V = n * s^3."""
    return float(n_points) * float(voxel_size) ** 3


@dataclass(frozen=True)
class AlphaSolid:
    """A closed solid made of Delaunay tetrahedra (dataset units)."""

    volume: float
    alpha: float
    vertices: np.ndarray
    """[N, 3] the input points."""
    tetrahedra: np.ndarray
    """[T, 4] kept tetrahedra."""
    faces: np.ndarray
    """[F, 3] boundary triangles, oriented outwards."""
    coverage: float
    """Fraction of input points that are vertices of a kept tetrahedron."""
    note: Optional[str] = None


def _tetra_geometry(points: np.ndarray, tets: np.ndarray):
    a = points[tets[:, 0]]
    u = points[tets[:, 1]] - a
    v = points[tets[:, 2]] - a
    w = points[tets[:, 3]] - a
    vxw = np.cross(v, w)
    det = np.einsum("ij,ij->i", u, vxw)
    num = (np.einsum("ij,ij->i", u, u)[:, None] * vxw + np.einsum("ij,ij->i", v, v)[:, None] * np.cross(w, u)
           + np.einsum("ij,ij->i", w, w)[:, None] * np.cross(u, v))
    with np.errstate(divide="ignore", invalid="ignore"):
        radius = np.linalg.norm(num, axis=1) / np.abs(2.0 * det)
    radius[~np.isfinite(radius)] = np.inf
    return np.abs(det) / 6.0, radius


def boundary_faces(points: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """Triangles that belong to exactly one of `tets`, oriented away from that tetrahedron."""
    if len(tets) == 0:
        return np.zeros((0, 3), dtype=np.int64)
    local = np.array([[1, 2, 3, 0], [0, 3, 2, 1], [0, 1, 3, 2], [0, 2, 1, 3]])
    all_faces = tets[:, local].reshape(-1, 4)  # three face vertices and the opposite vertex
    keys = np.sort(all_faces[:, :3], axis=1)
    _, inverse, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
    once = counts[inverse.reshape(-1)] == 1
    faces = all_faces[once]
    a, b, c, d = (points[faces[:, i]] for i in range(4))
    normal = np.cross(b - a, c - a)
    flip = np.einsum("ij,ij->i", normal, d - a) > 0
    tri = faces[:, :3].copy()
    tri[flip] = tri[flip][:, [0, 2, 1]]
    return tri


def alpha_solid(points: np.ndarray, spacing: float, ladder_ratio: float = 1.2, plateau_tol: float = 0.04,
                min_coverage: float = 0.95) -> AlphaSolid:
    """The alpha-complex solid of `points` [N, 3] with alpha chosen at the first volume plateau.

    spacing: the sampling step (median nearest-neighbour distance); the ladder starts at 1.5 * spacing.
    Raises TraitError for fewer than 4 points or a flat/collinear set (no enclosed volume).
    """
    points = np.asarray(points, dtype=np.float64)
    if len(points) < 4:
        raise TraitError(f"too few points for a volume ({len(points)})")
    centred = points - points.mean(axis=0)
    sv = np.linalg.svd(centred, compute_uv=False)
    if sv[0] <= 0 or sv[2] / sv[0] < 1e-6:
        raise TraitError("degenerate shape (flat or collinear points), no enclosed volume")
    try:
        tets = Delaunay(points).simplices
    except QhullError as err:
        raise TraitError(f"degenerate shape, Delaunay failed ({str(err).splitlines()[0]})") from err
    vol, radius = _tetra_geometry(points, tets)
    order = np.argsort(radius)
    r_sorted = radius[order]
    cum_vol = np.concatenate([[0.0], np.cumsum(vol[order])])
    point_min_r = np.full(len(points), np.inf)
    np.minimum.at(point_min_r, tets.reshape(-1), np.repeat(radius, 4))
    finite_r = r_sorted[np.isfinite(r_sorted)]
    if len(finite_r) == 0:
        raise TraitError("degenerate shape, no proper tetrahedra")
    start = max(1.5 * spacing, 1e-12)
    stop = float(finite_r[-1]) * ladder_ratio
    n_steps = max(2, int(np.ceil(np.log(stop / start) / np.log(ladder_ratio))) + 1)
    alphas = start * ladder_ratio ** np.arange(n_steps)
    volumes = cum_vol[np.searchsorted(r_sorted, alphas, side="right")]
    coverage = np.array([(point_min_r <= a).mean() for a in alphas])
    chosen = None
    for j in range(len(alphas) - 2):
        if volumes[j] > 0 and coverage[j] >= min_coverage and volumes[j + 2] <= volumes[j] * (1 + plateau_tol):
            chosen = j
            break
    note = None
    if chosen is None:
        chosen = len(alphas) - 1
        note = "no volume plateau; alpha = convex hull"
    alpha = float(alphas[chosen])
    kept = tets[radius <= alpha]
    return AlphaSolid(volume=float(volumes[chosen]), alpha=alpha, vertices=points, tetrahedra=kept,
                      faces=boundary_faces(points, kept), coverage=float(coverage[chosen]), note=note)


def convex_hull_volume(points: np.ndarray) -> float:
    """Volume of the convex hull (an upper bound for a solid sampled on its surface)."""
    try:
        return float(ConvexHull(np.asarray(points, dtype=np.float64)).volume)
    except (QhullError, ValueError) as err:
        raise TraitError(f"degenerate shape, convex hull failed ({str(err).splitlines()[0]})") from err

"""Leaf area and width by the first method that handles the leaf, and how far to trust them.

Real reconstructions give sparse, unevenly sampled, curled, holed leaves. Every leaf with enough
points to have a surface gets an area and a width from the first method that works (the `method`
column; a fallback also says why in `note`):

1. `arap`: the paper's path. 2D alpha shape of the leaf's midrib chart, hole filling, Loop
   subdivision (the three area stages `area_hull`, `area_repaired`, `area_subdivided`), ARAP
   flattening, every finite point mapped into the flattening (`leaf.dense_chart`), and the
   noise-corrected per-side quantile slabs of `leaf.robust_section_widths`.
2. `midrib chart`: when the mesh or ARAP fails, the same slabs in the midrib chart itself (arc
   length along the midrib x offset across it), which unrolls a drooping, twisted blade but not
   a curled cross-section.
3. `pca plane`: when there is no midrib chart, slabs in the points' PCA plane, the area scaled by
   the ratio of 3D to planar area of the same alpha mesh (three stages) in that plane. Library
   meshes were measured first, on a clean 6 x 1.5 cm strip of 2000 points: Open3D's ball pivoting
   (radii 1.5-6 spacings) covered 33-35 % of its area, and Open3D's alpha shape stops on coplanar
   points (Qhull precision error).

The slab counts follow the number of points (WIDTH_SLAB_POINTS, AREA_SLAB_POINTS): with the
fixed 50 slabs of earlier releases a leaf under ~1000 points had fewer than 20 points in every slab
and got no width at all (43 % of the real maize leaves of the development set).

`confidence` (0 to 1) = coverage x filled x support: coverage, the share of the leaf's points that
are vertices of its surface mesh (1 for the midrib chart method, which measures on the points);
filled, the share of that mesh's area that the alpha shape covered itself rather than hole repair;
support, the share of width slabs with enough points to measure. A leaf seen in part, patched, or measured on few
points scores low, so users can filter on it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Dict, Optional, Tuple

import numpy as np
from scipy.ndimage import uniform_filter1d
from scipy.spatial import cKDTree

from ipens_plugin.traits.leaf import arap_flatten, dense_chart, leaf_width, midrib_chart, robust_section_widths
from ipens_plugin.traits.length import Centerline
from ipens_plugin.traits.meshing import boundary_length, loop_subdivide, mesh_area, sheet_alpha_mesh
from ipens_plugin.traits.preprocess import mean_spacing, project_to_local_quadrics, voxel_downsample
from ipens_plugin.traits.shape import estimate_noise
from ipens_plugin.traits.volume import TraitError

RIM_INSET_VOXELS = 1.0 / 3.0
"""Mean inset of a down-sampled sheet's outermost points from its true rim, in voxel edges (a rim voxel's
centroid lies inside the edge; measured on flat and curved strips, 0.33 +- 0.02). `area_mesh` adds
perimeter x inset to the subdivided mesh area and `width_mesh` adds twice the inset."""
LEAF_ALPHA_SPACINGS = 2.5
"""Leaf alpha radius in units of the median point spacing: bridges the sampling gaps, not the rim's notches."""
MLS_NOISE_RADII = 3.0
MLS_MIN_RADIUS_VOXELS = 3.5
"""The patch radius is at least 3.5 voxel edges (2.8 mm at the leaf voxel, ~40 neighbours on a sheet sampled at the
voxel): a radius, not a neighbour count, so that a sparser sample of the same leaf is smoothed over the same patch
(real maize leaves at half their points: flat spread -2.7 % with 40 neighbours, -2.2 % with the radius)."""
MLS_MIN_NEIGHBOURS = 12
MLS_MAX_NEIGHBOURS = 400
MLS_MAX_MOVE_SIGMAS = 3.0
"""No point moves further than 3 sigma in the smoothing: a blade rolled tighter than the patch (a 300 deg roll of
2 mm radius) falls into its own patch from the far side, and the quadric pulled it across the roll (generated
rolled leaves read 38 % narrow, 40 % small; with the cap 5.6 % and 4.0 %). 2 sigma also cut what 2 mm noise needs
(area 4.1 -> 9.8 %); 3 sigma kept it (4.5 %) and left the real maize leaves' consistency as it was (within 0.3 %)."""
MESH_NOISE_VOXELS = 1.5
"""Mesh vertices at least 1.5 sigma apart (see `smooth_sheet`)."""
MESH_MIN_VERTICES = 150
WIDTH_SLAB_POINTS = 30
"""Mean points per width slab (WIDTH_MIN_SLABS to 50 slabs): a slab's side quantiles, and so its width, are then good to
~6 %."""
WIDTH_MIN_SLABS = 5
"""At least 5 width slabs: a leaf of few points (or a subsample of one) cut into 3 averaged each slab over a third of a
tapering blade and read narrow; at a quarter of their points the real maize leaves of 200-499 points read a median
9 % narrow so. With 5 slabs (7 or more points a side each) and the window below, real leaves' median width change at
50 / 25 % of their points and with 1 mm noise went 3.0-3.5 / 6.9-7.1 / 3.6-3.8 % -> 2.8-2.9 / 4.4-5.0 / 3.3-3.7 %
(two draws, docs/traits.md)."""
AREA_SLAB_POINTS = 80
"""Mean points per area slab (3 to 50 slabs): the area sums every slab, so it takes fewer, fuller ones (on the real
maize leaves finer slabs moved more when the leaf was subsampled: 45 points and at least 5 slabs gave a median area
change of 5.1 % at half the points, 80 points 4.6 %)."""
MAX_SLAB_MIN_POINTS = 20
"""A slab is measured when it holds at least half its share of points, capped at 20 (dense leaves)."""
MIN_SLAB_MIN_POINTS = 6
WIDTH_SMOOTH_FRACTION = 0.15
"""Running mean over 15 % of the width slabs before taking the widest: one slab's scatter does not set it (the widest
of many noisy slabs reads wide), and the window keeps most of a tapering blade's peak (a 9-of-50 median cut it by
2-4 %). Against a tenth: generated clean leaves read 0.9 -> 1.6 % (the peak a little flattened), noisy ones
2.5 -> 1.4 %; a fifth flattened clean leaves to 2.3 %, and a quadratic (Savitzky-Golay) filter, which keeps a peak,
scattered more on real leaves (25 % subsample: 5.5-6.1 % against 5.0 %)."""
WIDTH_PHASES = 4
"""`width` is the mean over 4 slab grids, shifted by quarters of a slab: where a grid's boundaries fall is chance, and a
subsampled leaf is cut elsewhere (real maize leaves, median width change at half the points 4.0 -> 3.3 %, at a
quarter 7.4 -> 6.9 %, with 1 mm noise 4.1 -> 3.7 %; 2 grids 3.4 / 7.6 / 3.5 %, 8 grids 3.3 / 6.9 / 3.5 %). The area
stays on one grid: shifted grids moved it more (two: 4.5 -> 5.8 % at half the points, their short end slabs read
few points), and grids whose end slabs absorb the shift left it as it was (4.5 %)."""


@dataclass(frozen=True)
class SheetSlabs:
    """Slab estimates of one flattened leaf."""

    width: float
    area: float
    support: float
    """Share of width slabs with enough points to be measured."""


def slab_estimates(flat: np.ndarray, axis_uv: np.ndarray, sigma: float) -> SheetSlabs:
    """Width (widest smoothed slab, mean over the WIDTH_PHASES grids that measure one) and area (sum of slabs).

    Flat points [M, 2], slabs across the PCA axis of `axis_uv`; support: the unshifted width grid's measured share.
    """
    n = len(flat)
    n_width = int(np.clip(n // WIDTH_SLAB_POINTS, WIDTH_MIN_SLABS, 50))
    min_width = int(np.clip(n // (2 * n_width), MIN_SLAB_MIN_POINTS, MAX_SLAB_MIN_POINTS))
    window = max(1, int(round(WIDTH_SMOOTH_FRACTION * n_width)))
    grids = [robust_section_widths(flat, axis_uv, sigma, n_sections=n_width, min_points=min_width,
                                   phase=k / WIDTH_PHASES)[0] for k in range(WIDTH_PHASES)]
    n_area = int(np.clip(n // AREA_SLAB_POINTS, 3, 50))
    min_area = int(np.clip(n // (2 * n_area), MIN_SLAB_MIN_POINTS, MAX_SLAB_MIN_POINTS))
    _, areas, _ = robust_section_widths(flat, axis_uv, sigma, n_sections=n_area, min_points=min_area,
                                        sample_levels=False)  # why: robust_section_widths
    measured = [widths for widths in grids if widths.max() > 0]  # a shifted grid can leave every slab short
    if not measured or areas.sum() <= 0:
        raise TraitError("degenerate shape (flattened leaf has no width)")
    width = float(np.mean([uniform_filter1d(widths, size=window, mode="nearest").max() for widths in measured]))
    return SheetSlabs(width=width, area=float(areas.sum()), support=float((grids[0] > 0).mean()))


def _near_sheet(points: np.ndarray, dense: np.ndarray, spacing: float, sigma: float) -> np.ndarray:
    """The dense points near the down-sampled sheet: floaters go, the scatter the noise correction needs stays."""
    near, _ = cKDTree(points).query(dense, k=1)
    return dense[near <= max(LEAF_ALPHA_SPACINGS * spacing, 4.0 * sigma)]


def _arap(points: np.ndarray, chart: np.ndarray, spacing: float, voxel: float, dense: np.ndarray,
          sigma: float, out: Dict[str, float]) -> Tuple[SheetSlabs, float, float]:
    """Method 1; fills `out` with the mesh stages as it goes (kept when a later step fails). Returns (slabs, coverage, filled)."""
    faces_rep, coverage, filled = _mesh_stages(points, chart, spacing, voxel, out)
    used = np.unique(faces_rep.reshape(-1))
    arap = arap_flatten(points, faces_rep, chart)
    width_mesh, out["width_max_raw"] = leaf_width(arap.uv, faces_rep)
    out["width_mesh"] = width_mesh + 2.0 * RIM_INSET_VOXELS * voxel
    out["arap_energy"] = arap.energy
    flat = dense_chart(points, arap.uv, _near_sheet(points, dense, spacing, sigma))
    return slab_estimates(flat, arap.uv[used], sigma), coverage, filled


def _mesh_stages(points: np.ndarray, chart: np.ndarray, spacing: float, voxel: float,
                 out: Dict[str, object]) -> Tuple[np.ndarray, float, float]:
    """The paper's three area stages of the chart's alpha mesh into `out`: (repaired faces, coverage, filled)."""
    faces_alpha, faces_rep = sheet_alpha_mesh(points, chart, alpha=LEAF_ALPHA_SPACINGS * spacing)
    out["area_hull"] = mesh_area(points, faces_alpha)
    out["area_repaired"] = mesh_area(points, faces_rep)
    sub_v, sub_f = loop_subdivide(points, faces_rep, 1)
    out["area_subdivided"] = mesh_area(sub_v, sub_f)
    out["area_mesh"] = out["area_subdivided"] + boundary_length(points, faces_rep) * RIM_INSET_VOXELS * voxel
    coverage = len(np.unique(faces_rep.reshape(-1))) / len(points)
    return faces_rep, coverage, float(out["area_hull"]) / max(float(out["area_repaired"]), 1e-30)


def smooth_sheet(points: np.ndarray, dense: np.ndarray, voxel: float) -> Tuple[np.ndarray, float, float]:
    """(mesh vertices, noise sigma of `dense`, their voxel edge): the leaf's surface before meshing.

    Points move onto their local quadric (`preprocess.project_to_local_quadrics`), not a plane, because a
    plane fit over a curled blade pulls its sides to the chord (a U-shaped rice blade lost 14 % of its
    width). The patch grows with the noise to a radius of MLS_NOISE_RADII sigma, and no point moves further than
    MLS_MAX_MOVE_SIGMAS sigma (a tight roll inside the patch is not noise). What scatter the fit
    leaves (sigma sqrt(6 / k)) crumples a mesh whose edges are not much longer, and ARAP unfolds the
    crumples into width (2 mm noise: +36 %), so the vertices are then down-sampled at a voxel edge of at
    least MESH_NOISE_VOXELS sigma, or at `voxel`, or not at all: whichever first keeps MESH_MIN_VERTICES.
    """
    sigma = estimate_noise(dense)
    spacing = mean_spacing(points)
    radius = max(MLS_NOISE_RADII * sigma, MLS_MIN_RADIUS_VOXELS * voxel)
    k = int(np.clip(np.pi * (radius / max(spacing, 1e-12)) ** 2, MLS_MIN_NEIGHBOURS, MLS_MAX_NEIGHBOURS))
    smooth = project_to_local_quadrics(points, min(k, len(points)), iterations=2,
                                       max_move=MLS_MAX_MOVE_SIGMAS * sigma)
    for edge in (max(voxel, MESH_NOISE_VOXELS * sigma), voxel):
        vertices = voxel_downsample(smooth, edge)
        if len(vertices) >= MESH_MIN_VERTICES:
            return vertices, sigma, edge
    return smooth, sigma, 0.0


def leaf_surface(points: np.ndarray, line: Optional[Centerline], spacing: float, voxel: float,
                 dense: np.ndarray, sigma: float) -> Tuple[Dict[str, object], Optional[str]]:
    """Area, width, their intermediate figures, `method` and `confidence` of one leaf, and a note for a fallback.

    points: [N, 3] pre-processed (down-sampled, plane-projected) leaf points; line: their midrib (None
    where it could not be fitted); dense: [M, 3] every finite input point (the slabs' samples); sigma:
    their noise (`smooth_sheet`). Raises TraitError when no method finds a surface (too small or degenerate).
    """
    out: Dict[str, object] = {}
    out["noise_sigma"] = sigma
    reasons = []
    chart = None
    if line is not None:
        try:
            midrib = midrib_chart(points, line, bin_width=max(3.0 * spacing, line.length / 100.0))
            chart, out["curl_radius"] = midrib.uv, midrib.curl_radius
        except TraitError as err:
            reasons.append(f"midrib chart: {err}")
    if chart is not None:
        try:
            slabs, coverage, filled = _arap(points, chart, spacing, voxel, dense, sigma, out)
            out.update(area=slabs.area, width=slabs.width, method="arap",
                       confidence=coverage * filled * slabs.support)
            return out, None
        except TraitError as err:
            reasons.append(f"ARAP chart: {err}")
        try:
            slabs = slab_estimates(chart, chart, sigma)
            filled = float(out["area_hull"]) / float(out["area_repaired"]) if out.get("area_repaired") else 1.0
            out.update(area=slabs.area, width=slabs.width, method="midrib chart", confidence=filled * slabs.support)
            return out, "; ".join(reasons + ["area and width from the midrib chart"])
        except TraitError as err:
            reasons.append(f"midrib chart slabs: {err}")
    centred = points - points.mean(axis=0)
    _, sv, vt = np.linalg.svd(centred, full_matrices=False)
    if len(sv) < 2 or sv[1] <= 1e-9 * max(sv[0], 1e-30):
        raise TraitError("; ".join(["degenerate shape (collinear points)"] + reasons))
    plane = centred @ vt[:2].T
    try:
        slabs = slab_estimates(plane, plane, sigma)
        faces, coverage, filled = _mesh_stages(points, plane, spacing, voxel, out)
    except TraitError as err:
        raise TraitError("; ".join(reasons + [f"PCA plane: {err}"])) from err
    # the slabs' planar area, raised by how much the mesh's 3D area exceeds its shadow on the plane (curvature)
    shadow = mesh_area(np.column_stack([plane, np.zeros(len(plane))]), faces)
    out.update(area=slabs.area * float(out["area_repaired"]) / max(shadow, 1e-30), width=slabs.width,
               method="pca plane", confidence=coverage * filled * slabs.support)
    return out, "; ".join(reasons + ["area and width from slabs in the PCA plane, area scaled by the alpha mesh's "
                                     "3D / planar area"])

"""Leaf sheet: a midrib chart, the ARAP flattening (cotangent weights) and the leaf width.

Chart (the ARAP initialisation, in place of LSCM or a PCA projection, because it already unrolls a
drooping, twisted blade): u = arc length of the point's foot on the midrib, v = offset along the
blade's local across-direction (the main direction of the cross-section, orthogonal to the
midrib tangent, with a consistent sign along the leaf).

ARAP (Liu et al. 2008, local/global): each triangle t has its own isometric 2D coordinates x^t;
the energy sum_t sum_(i,j) w_ij ||(u_i - u_j) - R_t (x_i - x_j)||^2 with cotangent weights is
minimised by alternating the best rotation R_t per triangle (SVD) and one sparse linear solve of
the cotangent Laplacian for all u (one vertex pinned per connected component).

Width (paper s2-s4): PCA direction w of the flat coordinates, n cross-sections perpendicular to w
across its range; each section's width is the extent of the mesh edges it cuts (exact linear
interpolation on the mesh), and the leaf width is the widest section. `width` takes the widest
of the section profile after a 3-section running median (one noisy section does not set it);
`width_max_raw` is the paper's plain maximum. Both follow the mesh's rim, which noise pushes out.

Noise-robust width and area (`dense_chart`, `robust_section_widths`): every input point is mapped
into the flattening, and slabs across the leaf give a width from the 90 % quantile of each side's
distances from the slab's middle, the noise's blur of the rim taken out (each side on its own, so
one-sided sampling does not narrow it; a quantile, so an interior hole does not widen it), and an
area from those widths and the points' counts. `midrib_chart` follows a curled section's
arc, so a U-shaped or rolled blade starts ARAP unrolled.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Tuple

import numpy as np
from scipy.ndimage import median_filter, uniform_filter1d
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.sparse.linalg import factorized
from scipy.special import ndtr
from scipy.spatial import cKDTree

from ipens_plugin.traits.length import Centerline
from ipens_plugin.traits.meshing import check_manifold
from ipens_plugin.traits.volume import TraitError


def _arc_coordinate(x: np.ndarray, y: np.ndarray) -> Tuple[np.ndarray, float]:
    """Across coordinate of one cross-section's points (x along its main direction, y across, midrib at 0).

    A curled or rolled blade's section is close to a circular arc: where the algebraic (Kasa) circle fit
    has a radius under CURL_RADIUS_SPREADS x the section's spread and leaves under CURL_FIT_GAIN of the
    scatter about the straight section (a flat or noisy section fits no better than its line, and a
    collinear one fits any circle through it), the coordinate is the arc length from
    the midrib's foot around that circle, which unrolls a U or a roll that a projection would fold onto
    itself; otherwise it is x. Returns (coordinate, the arc's radius; inf for a section read as straight).
    """
    spread = float(np.sqrt(np.mean(x * x + y * y)))
    if len(x) >= 5 and spread > 0:
        design = np.stack([2.0 * x, 2.0 * y, np.ones_like(x)], axis=1)
        (a, b, c), *_ = np.linalg.lstsq(design, x * x + y * y, rcond=None)
        radius = float(np.sqrt(max(c + a * a + b * b, 0.0)))
        residual = float(np.sqrt(np.mean((np.hypot(x - a, y - b) - radius) ** 2)))
        if 0 < radius < CURL_RADIUS_SPREADS * spread and residual < CURL_FIT_GAIN * float(np.std(y)):
            angle = np.arctan2(y - b, x - a) - np.arctan2(-b, -a)
            angle = (angle + np.pi) % (2.0 * np.pi) - np.pi
            return radius * angle, radius
    return x, np.inf


CURL_RADIUS_SPREADS = 1.5
"""A section is read as an arc when its fitted circle's radius is under 1.5 x the section's RMS spread (a flat
or gently bent blade fits a far larger circle; a U-shaped one fits a radius of about its spread)."""
CURL_FIT_GAIN = 0.5
CURLED_MIN_SHARE = 1.0 / 3.0
"""A leaf curls when a third of its sections do: at the 0.8 mm leaf voxel a rolled wheat blade of 1 mm radius reads
about half its sections as arcs (0.48 on one generated blade), flat and noisy blades 0-2 %."""


@dataclass(frozen=True)
class MidribChart:
    uv: np.ndarray
    """[N, 2] (arc length along the midrib, signed across-offset), dataset units."""
    curl_radius: float
    """Median arc radius of the curled sections where at least CURLED_MIN_SHARE of the sections are, else inf (dataset units)."""


def midrib_chart(points: np.ndarray, line: Centerline, bin_width: float) -> MidribChart:
    """The chart (arc length, signed across-offset) of the leaf points around its midrib, and how tightly it curls.

    The across-offset follows a curled section's arc (`_arc_coordinate`), so U-shaped and rolled blades
    unroll in the chart as flat ones do.
    """
    s = line.s
    offset = points - line.foot
    # remove the along-midrib component
    offset = offset - np.einsum("ij,ij->i", offset, line.tangent)[:, None] * line.tangent
    lo, hi = s.min(), s.max()
    n_bins = max(1, int(np.ceil((hi - lo) / bin_width)))
    b = np.minimum(((s - lo) / (hi - lo + 1e-12) * n_bins).astype(np.int64), n_bins - 1)
    across = np.zeros((n_bins, 3))
    valid = np.zeros(n_bins, dtype=bool)
    for k in range(n_bins):
        sel = offset[b == k]
        if len(sel) >= 3:
            _, _, vt = np.linalg.svd(sel - sel.mean(axis=0), full_matrices=False)
            across[k], valid[k] = vt[0], True
    if not valid.any():
        raise TraitError("degenerate shape (no cross-section has three points)")
    idx = np.flatnonzero(valid)
    for k in range(n_bins):  # empty bins take the nearest valid direction
        if not valid[k]:
            across[k] = across[idx[np.argmin(np.abs(idx - k))]]
    for k in range(1, n_bins):  # consistent sign along the leaf
        if across[k] @ across[k - 1] < 0:
            across[k] = -across[k]
    x = np.einsum("ij,ij->i", offset, across[b])
    # the second section axis completes a right-handed frame with the tangent, so arcs turn the same way
    y = np.einsum("ij,ij->i", offset, np.cross(line.tangent, across[b]))
    v = x.copy()
    radii = []
    for k in np.unique(b):
        sel = b == k
        v[sel], radius = _arc_coordinate(x[sel], y[sel])
        radii.append(radius)
    curled = np.isfinite(radii)
    curl_radius = float(np.median(np.asarray(radii)[curled])) if curled.mean() >= CURLED_MIN_SHARE else np.inf
    return MidribChart(np.stack([s - lo, v], axis=1), curl_radius)


def _local_frames(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """[F, 3, 2] each triangle laid flat isometrically, counter-clockwise."""
    p0, p1, p2 = (vertices[faces[:, i]] for i in range(3))
    e1 = p1 - p0
    e2 = p2 - p0
    l1 = np.linalg.norm(e1, axis=1)
    x_axis = e1 / l1[:, None]
    x2 = np.einsum("ij,ij->i", e2, x_axis)
    y2 = np.linalg.norm(e2 - x2[:, None] * x_axis, axis=1)
    out = np.zeros((len(faces), 3, 2))
    out[:, 1, 0] = l1
    out[:, 2, 0] = x2
    out[:, 2, 1] = y2
    return out


def _cotangents(local: np.ndarray) -> np.ndarray:
    """[F, 3] cotangent of the angle at each corner (corner k is opposite edge (k+1, k+2))."""
    cots = np.zeros(local.shape[:2])
    for k in range(3):
        a = local[:, (k + 1) % 3] - local[:, k]
        b = local[:, (k + 2) % 3] - local[:, k]
        cross = np.abs(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0])
        cots[:, k] = np.einsum("ij,ij->i", a, b) / np.maximum(cross, 1e-20)
    return cots


@dataclass(frozen=True)
class ArapResult:
    uv: np.ndarray
    """[N, 2] flat coordinates (dataset units)."""
    energy: float
    """Final ARAP energy divided by the mesh's sum of squared edge lengths (0 for a developable sheet)."""
    iterations: int


def arap_flatten(vertices: np.ndarray, faces: np.ndarray, init_uv: np.ndarray, iterations: int = 30,
                 tol: float = 1e-7) -> ArapResult:
    """As-rigid-as-possible parameterisation of a triangle mesh, from `init_uv` [N, 2]."""
    vertices = np.asarray(vertices, np.float64)
    faces = np.asarray(faces, np.int64)
    check_manifold(faces)
    n = len(vertices)
    local = _local_frames(vertices, faces)
    if not np.all(np.isfinite(local)) or np.any(local[:, 2, 1] <= 0):
        raise TraitError("degenerate mesh (zero-area triangles)")
    # clamp: obtuse triangles give negative cotangents, which can make the Laplacian indefinite
    cots = np.clip(_cotangents(local), 1e-3, 1e3)
    # edge (i, j) of corner k: i = k+1 (its head), j = k+2 (its tail), weight cot_k / 2
    heads = [faces[:, (k + 1) % 3] for k in range(3)]
    tails = [faces[:, (k + 2) % 3] for k in range(3)]
    ii, jj = np.concatenate(heads), np.concatenate(tails)
    ww = 0.5 * np.concatenate([cots[:, k] for k in range(3)])
    lap = coo_matrix((np.concatenate([ww, ww, -ww, -ww]),
                      (np.concatenate([ii, jj, ii, jj]), np.concatenate([ii, jj, jj, ii]))), shape=(n, n)).tocsr()
    adjacency = coo_matrix((np.ones(len(ii)), (ii, jj)), shape=(n, n))
    _, comp = connected_components(adjacency, directed=False)
    used = np.zeros(n, dtype=bool)
    used[faces.reshape(-1)] = True
    pinned = np.zeros(n, dtype=bool)
    for c in np.unique(comp):
        members = np.flatnonzero((comp == c) & used)
        pinned[members[0] if len(members) else np.flatnonzero(comp == c)[0]] = True
    pinned |= ~used
    free = np.flatnonzero(~pinned)
    uv = np.asarray(init_uv, np.float64).copy()
    if len(free) == 0:
        return ArapResult(uv, 0.0, 0)
    solve = factorized(lap[free][:, free].tocsc())
    lap_fp = lap[free][:, np.flatnonzero(pinned)]
    x_edges = [local[:, (k + 1) % 3] - local[:, (k + 2) % 3] for k in range(3)]  # [F, 2] per corner
    scale = sum(float((w_k * (x_k ** 2).sum(axis=1)).sum()) for w_k, x_k in zip(cots.T, x_edges))
    energy_prev = np.inf
    energy = np.inf
    it = 0
    for it in range(1, iterations + 1):
        # local step: the rotation R(angle) maximising tr(R^T C), C = sum_k cot_k du_k x_k^T, is angle =
        # atan2(C10 - C01, C00 + C11): the proper-rotation Procrustes solution in 2D, in closed form (with a batched
        # SVD and a reflection fix, the same rotations, the whole flattening took 3-4x as long)
        du = [uv[h] - uv[t] for h, t in zip(heads, tails)]
        c_sum = sum(w * (d * x).sum(axis=1) for w, d, x in zip(cots.T, du, x_edges))
        c_skew = sum(w * (d[:, 1] * x[:, 0] - d[:, 0] * x[:, 1]) for w, d, x in zip(cots.T, du, x_edges))
        angle = np.arctan2(c_skew, c_sum)
        cos, sin = np.cos(angle), np.sin(angle)
        rotated = [np.stack([cos * x[:, 0] - sin * x[:, 1], sin * x[:, 0] + cos * x[:, 1]], axis=1) for x in x_edges]
        # global step: L u = b
        rhs = np.zeros((n, 2))
        for w, h, t, rx in zip(cots.T, heads, tails, rotated):
            for c in range(2):
                rhs[:, c] += np.bincount(h, weights=0.5 * w * rx[:, c], minlength=n)
                rhs[:, c] -= np.bincount(t, weights=0.5 * w * rx[:, c], minlength=n)
        b = rhs[free] - lap_fp @ uv[pinned]
        uv[free, 0] = solve(b[:, 0])
        uv[free, 1] = solve(b[:, 1])
        energy = sum(float((w * ((uv[h] - uv[t] - rx) ** 2).sum(axis=1)).sum())
                     for w, h, t, rx in zip(cots.T, heads, tails, rotated))
        energy /= max(scale, 1e-30)
        if energy_prev - energy < tol * max(energy_prev, 1e-12) and it > 1:
            break
        energy_prev = energy
    if not np.all(np.isfinite(uv)):
        raise TraitError("ARAP flattening diverged")
    return ArapResult(uv, energy, it)


def section_widths(uv: np.ndarray, faces: np.ndarray, n_sections: int = 100) -> Tuple[np.ndarray, np.ndarray]:
    """(positions s_k [n+1], widths W_k [n+1]) of cross-sections perpendicular to the PCA axis of `uv`."""
    used = np.unique(faces.reshape(-1))
    centred = uv[used] - uv[used].mean(axis=0)
    _, _, vt = np.linalg.svd(centred, full_matrices=False)
    w = vt[0]
    w_perp = np.array([-w[1], w[0]])
    a = uv @ w
    b = uv @ w_perp
    edges = np.unique(np.sort(faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1), axis=0)
    a0, a1 = a[edges[:, 0]], a[edges[:, 1]]
    b0, b1 = b[edges[:, 0]], b[edges[:, 1]]
    s_min, s_max = a[used].min(), a[used].max()
    positions = s_min + np.arange(n_sections + 1) / n_sections * (s_max - s_min)
    widths = np.zeros(n_sections + 1)
    for k, s_k in enumerate(positions):
        lo, hi = np.minimum(a0, a1), np.maximum(a0, a1)
        cut = (lo <= s_k) & (hi >= s_k) & (hi > lo)
        if not cut.any():
            continue
        t = (s_k - a0[cut]) / (a1[cut] - a0[cut])
        bb = b0[cut] + t * (b1[cut] - b0[cut])
        widths[k] = bb.max() - bb.min()
    return positions, widths


def leaf_width(uv: np.ndarray, faces: np.ndarray, n_sections: int = 100) -> Tuple[float, float]:
    """(width, width_max_raw): the widest cross-section after a 3-section running median, and the plain maximum."""
    _, widths = section_widths(uv, faces, n_sections)
    if widths.max() <= 0:
        raise TraitError("degenerate shape (flattened leaf has no width)")
    return float(median_filter(widths, size=3, mode="nearest").max()), float(widths.max())


def dense_chart(vertices: np.ndarray, uv: np.ndarray, dense: np.ndarray, k: int = 12) -> np.ndarray:
    """[M, 2] flat coordinates of the full-density points `dense` [M, 3] near a flattened mesh (vertices [N, 3], uv [N, 2]).

    Each dense point takes the flat coordinates of its nearest vertex plus its offset in that vertex's
    tangent plane, mapped by the vertex's local linear map (least squares over its k nearest vertices);
    the offset along the normal (noise across the sheet) is dropped.
    """
    tree = cKDTree(vertices)
    k = min(k, len(vertices))
    _, idx = tree.query(vertices, k=k)
    d3 = vertices[idx] - vertices[:, None, :]
    d2 = uv[idx] - uv[:, None, :]
    _, _, vt = np.linalg.svd(d3, full_matrices=False)
    tangent = vt[:, :2, :]  # [N, 2, 3]
    t_off = np.einsum("nkj,nij->nki", d3, tangent)  # [N, k, 2]
    gram = np.einsum("nki,nkj->nij", t_off, t_off) + 1e-12 * np.eye(2)
    jac = np.linalg.solve(gram, np.einsum("nki,nkj->nij", t_off, d2))  # [N, 2, 2]: tangent offset -> uv offset
    _, near = tree.query(dense, k=1)
    off = np.einsum("mj,mij->mi", dense - vertices[near], tangent[near])
    return uv[near] + np.einsum("mi,mij->mj", off, jac[near])


FAR_AWAY_SIGMAS = 1e3
"""A far rim this many sigma away sends no points across the middle (G(-1000) is 0 in floating point)."""
RIM_QUANTILE = 0.9
"""Each side of a slab is measured at the 90 % quantile of its points' distances from the slab's middle."""


JUDGE_MIN_SLABS = 6
"""From 6 slabs on, a slab is judged reliable by the mean width of it and its neighbours, not by its own width alone:
judged by its own noisy width, a slab that read wide kept that width and one that read narrow was counted by its points
at a neighbour's density, so noisy blades read large (generated leaves, area under 1 mm noise 2.6 -> 1.9 % median
|error|, 2 mm 8.4 -> 4.1 %). Fewer slabs keep their own width: there the neighbours are distant parts of the blade."""


FAR_RIM_ROUNDS = 3
"""Rounds of re-solving each side with the other side's extent: a narrow blade under noise (2 mm on a 1 cm rice blade)
has its far rim within a few sigma of the middle; three rounds move the extents by under 0.1 %."""


def _smeared_tail(t: np.ndarray) -> np.ndarray:
    """G(t) = t Phi(t) + phi(t): the integral of the normal CDF up to t (the mass of a blurred half-line)."""
    return t * ndtr(t) + np.exp(-0.5 * t * t) / np.sqrt(2.0 * np.pi)


def sample_quantile_level(q: float, n: np.ndarray) -> np.ndarray:
    """The expected level F(np.quantile(x, q)) of n samples of any continuous F: (q (n - 1) + 1) / (n + 1), not q.

    np.quantile interpolates between the order statistics around position q (n - 1), and the k-th of n sits at
    level k / (n + 1) on average. So a side of 15 points read at 0.9 sits at 0.85 on average, and a sparse slab
    read as if it sat at 0.9 came out 5 % narrow (10 % at 7 points a side): its width followed the sampling, and
    a leaf subsampled to a quarter of its points read narrower.
    """
    n = np.asarray(n, dtype=np.float64)
    return (q * (n - 1.0) + 1.0) / (n + 1.0)


def side_extent(d_q: np.ndarray, q: float, sigma: float, far: Optional[np.ndarray] = None,
                sizes: Optional[np.ndarray] = None, iterations: int = 60) -> np.ndarray:
    """Extent L of one side of a strip whose distances from an inner line have q-quantile `d_q`, under noise sigma.

    Distances d >= 0 from a line inside the strip are uniform on [0, L] when clean (d_q = q L). Jitter of
    standard deviation sigma across the strip gives them the density Phi((L - d) / sigma) - Phi((-F - d) / sigma)
    (the near rim at L blurred, and points of the far side, whose rim is at -F, crossing the line; `far` = F,
    None for a far side much wider than sigma). Its mass up to x is M(x) = sigma [G(L / s) - G((L - x) / s)
    - G(-F / s) + G((-F - x) / s)]; L solves M(d_q) = q M(inf), one root, found by bisection for every entry.
    sizes: the points behind each d_q, where d_q is np.quantile of a sample. It then sits at the order statistic's
    mean level (`sample_quantile_level`), and, where the noise bends the density, beyond the quantile of that level
    by the second-order term p (1 - p) / (2 (n + 2)) * (-f' / f^3) (the expansion of an order statistic's mean
    in the inverse distribution's curvature), which is taken off first: without it a side of 15 points
    with sigma a sixth of its extent read 2.3 % wide on average.
    """
    d_q = np.asarray(d_q, dtype=np.float64)
    if sizes is not None:
        sizes = np.maximum(np.asarray(sizes, dtype=np.float64), 2.0)  # a quantile needs two points
    level = q if sizes is None else sample_quantile_level(q, sizes)
    if sigma <= 0:
        return d_q / level
    f = np.full_like(d_q, FAR_AWAY_SIGMAS * sigma) if far is None else np.asarray(far, dtype=np.float64)
    extent = _solve_extent(d_q, level, sigma, f, iterations)
    if sizes is None:
        return extent
    # second order, so the excess is read at the first solution's extent, and the extent solved again without it
    excess = _order_statistic_excess(d_q, extent, f, sigma, level, sizes)
    return _solve_extent(np.maximum(d_q - excess, 0.0), level, sigma, f, iterations)


def _solve_extent(d_q: np.ndarray, level: np.ndarray, sigma: float, far: np.ndarray, iterations: int) -> np.ndarray:
    """L with M(d_q) = level * M(inf) (`side_extent`), by bisection for every entry."""
    far_tail = _smeared_tail(-far / sigma)
    far_part = _smeared_tail((-far - d_q) / sigma) - far_tail
    lo = np.zeros_like(d_q)
    hi = d_q / level + 10.0 * sigma
    for _ in range(iterations):
        mid = 0.5 * (lo + hi)
        total = _smeared_tail(mid / sigma) - far_tail
        below = _smeared_tail(mid / sigma) - _smeared_tail((mid - d_q) / sigma) + far_part > level * total
        lo = np.where(below, mid, lo)
        hi = np.where(below, hi, mid)
    return 0.5 * (lo + hi)


def _order_statistic_excess(x: np.ndarray, extent: np.ndarray, far: np.ndarray, sigma: float, level: np.ndarray,
                            sizes: np.ndarray) -> np.ndarray:
    """How far the mean of a sample quantile at `level` lies beyond the distribution's quantile there (second order).

    The side's density is f = (Phi(a) - Phi(b)) / Z with a = (L - x) / sigma, b = (-F - x) / sigma and
    Z = M(inf) = sigma (G(L / sigma) - G(-F / sigma)), so -f' / f^3 = (phi(a) - phi(b)) Z^2 / (sigma (Phi(a) - Phi(b))^3).
    """
    a, b = (extent - x) / sigma, (-far - x) / sigma
    mass = ndtr(a) - ndtr(b)
    bend = (np.exp(-0.5 * a * a) - np.exp(-0.5 * b * b)) / np.sqrt(2.0 * np.pi)
    z = sigma * (_smeared_tail(extent / sigma) - _smeared_tail(-far / sigma))
    with np.errstate(divide="ignore", invalid="ignore"):
        excess = level * (1.0 - level) / (2.0 * (sizes + 2.0)) * bend * z * z / (sigma * mass ** 3)
    return np.where(mass > 0, excess, 0.0)


def _slab_extents(b: np.ndarray, bins: np.ndarray, counts: np.ndarray, sigma: float, min_points: int,
                  sample_levels: bool) -> np.ndarray:
    """Per-slab width: the sum of both sides' noise-corrected extents (`side_extent`) from the slab's middle.

    Why a quantile of each side and not the slab's variance: points missing inside the blade (a hole, a patch the
    cameras did not see) raise the variance, and a section with its inner half missing reads 32 % wide, while
    its 90 % quantile moves by 5 %; the quantile of a uniform side has a relative error of 0.33 / sqrt(n) against
    0.45 / sqrt(n) for the variance, so sparse leaves scatter less. Each side is uniform about any middle inside
    the strip, so the sum does not depend on where the middle falls, and a side sampled more densely than the
    other weighs the same: the middle is the midpoint of the second-lowest and second-highest points (one stray
    point does not move it, nor does the density on either side). With `sample_levels` each side's quantile is read
    as that of a sample of its size (`side_extent`'s sizes): read at RIM_QUANTILE, a side of n points comes out about
    1 / (n + 1) narrow, so the width of a sparse slab follows its sampling. Slabs under `min_points` get 0.
    """
    n = len(counts)
    order = np.lexsort((b, bins))
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64)
    widths = np.zeros(n)
    measured = np.flatnonzero(counts >= max(min_points, 4))
    quantiles = np.zeros((len(measured), 2))
    sizes = np.zeros((len(measured), 2))
    for row, k in enumerate(measured):
        section = b[order[starts[k]:starts[k] + int(counts[k])]]
        middle = 0.5 * (section[1] + section[-2])
        for side, d in enumerate((middle - section[section < middle], section[section >= middle] - middle)):
            quantiles[row, side] = np.quantile(d, RIM_QUANTILE) if len(d) >= 2 else 0.0
            sizes[row, side] = len(d)
    if len(measured):
        sizes = sizes if sample_levels else None
        extents = side_extent(quantiles, RIM_QUANTILE, sigma, sizes=sizes)
        for _ in range(FAR_RIM_ROUNDS):  # each side's crossing points depend on the other side's extent
            extents = side_extent(quantiles, RIM_QUANTILE, sigma, far=extents[:, ::-1], sizes=sizes)
        widths[measured] = extents.sum(axis=1)
    return widths


def robust_section_widths(uv: np.ndarray, axis_uv: np.ndarray, sigma: float = 0.0, n_sections: int = 50,
                          min_points: int = 20, reliable_fraction: float = 0.5, phase: float = 0.0,
                          sample_levels: bool = True) -> Tuple[np.ndarray, np.ndarray, float]:
    """(widths [n], areas [n], section step) of a flat sheet from the spread of its points, corrected for noise.

    `phase` in [0, 1) shifts the slab boundaries back by that fraction of a step: the grid then has n_sections + 1
    slabs, the first (1 - phase) and the last phase of a step long inside the sheet (their areas follow those lengths).

    Sections are slabs perpendicular to the PCA axis of `axis_uv`; a slab's width is the sum of its two
    sides' extents from the 90 % quantile of their distances, corrected for in-plane noise of standard
    deviation `sigma` (`_slab_extents`), where the extreme points of the paper's min/max grow with the
    noise and the variance grows with interior holes. A slab's area is W x step where the mean width of it and its
    two neighbours is at least `reliable_fraction` of the largest such mean; narrower slabs (a tapering tip, where the
    width changes within the slab, or the noise blurred past an end) take
    the area of their points at the density (points per unit area) of the nearest reliable slab, so
    no point's area is lost and one-sided density changes are followed. Slabs with fewer than
    `min_points` points get width 0.

    sample_levels: each side's quantile is read at the level its sample's size puts it (`side_extent`'s sizes); False
    reads it at RIM_QUANTILE, which reads a side of n points about 1 / (n + 1) narrow. The area takes False
    (`leaf_surface.slab_estimates`), because reading its slabs at their sample levels uncovered biases that the
    narrow reading about offsets on noisy leaves: the slabs run from the outermost points, which noise carries past
    the ends, and generated leaves with 1 mm noise read their slabs ~2 % wide even at their sample levels (a
    20 x 1.2 strip does not: the leaf's chart, whose crumples ARAP unfolds, is the suspect). Read at their sample
    levels, generated leaves with 2 mm noise read their area 6.6 % large (2.8 % so, target 5 %), even with the end
    slabs' lengths read noise-aware from their points.
    """
    centred = axis_uv - axis_uv.mean(axis=0)
    _, _, vt = np.linalg.svd(centred, full_matrices=False)
    w = vt[0]
    a = uv @ w
    b = uv @ np.array([-w[1], w[0]])
    lo, hi = a.min(), a.max()
    step = (hi - lo) / n_sections
    n = n_sections + (1 if phase > 0 else 0)
    bins = np.minimum(((a - lo) / max(step, 1e-12) + phase).astype(np.int64), n - 1)
    counts = np.bincount(bins, minlength=n).astype(np.float64)
    widths = _slab_extents(b, bins, counts, sigma, min_points, sample_levels)
    lengths = np.full(n, step)
    if phase > 0:
        lengths[0], lengths[-1] = (1.0 - phase) * step, phase * step
    areas = widths * lengths
    judged = uniform_filter1d(widths, size=3, mode="mirror") if n >= JUDGE_MIN_SLABS else widths
    good = np.flatnonzero((widths > 0) & (judged >= reliable_fraction * judged.max()))
    if len(good):
        density = counts[good] / areas[good]
        bad = np.setdiff1d(np.arange(n), good)
        if len(bad):
            nearest = np.argmin(np.abs(good[None, :] - bad[:, None]), axis=1)
            areas[bad] = counts[bad] / density[nearest]
    return widths, areas, float(step)

"""Leaf and stem length.

Two methods:
- `paper_walk_length`: the paper's steps s1-s5. PCA main axis v1, end points e_s / e_t at the
  extremes along v1, a greedy KD-tree KNN walk from e_s that only takes steps within theta_max =
  pi/2 of v1, down-sampling of the base points and the sum of segment lengths. It is reported as
  `length_walk`. Its weaknesses: the walk zig-zags across the blade (inflating the length), and a
  leaf that droops back past the perpendicular of v1 cannot be followed beyond the turn.
- `centerline`: the length reported as `length`. The two ends are the geodesic diameter of a k-NN
  graph (double sweep), which follows a drooping leaf. Points are binned by geodesic distance
  from one end, the bin centroids form a midrib polyline, which is smoothed; then every point is
  projected onto the polyline and the bins are rebuilt along that arc length (perpendicular
  cross-sections), twice. The length is the arc-length range of the projected points, with the
  polyline extended along its end tangents, so a pointed tip, a square leaf base and a stem's cut
  end all count in full, and centroid averaging removes the across-blade zig-zag; plus each end's
  expected gap beyond its outermost point (`end_gaps`), which grows as the sampling thins.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Tuple

import numpy as np
from scipy.sparse import coo_matrix, csr_matrix
from scipy.sparse.csgraph import connected_components, dijkstra
from scipy.spatial import cKDTree
from scipy.special import gammaln

from ipens_plugin.traits.volume import TraitError


def pca_frame(points: np.ndarray) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(centroid [3], axes [3, 3] rows by decreasing variance, variances [3])."""
    centroid = points.mean(axis=0)
    cov = np.cov((points - centroid).T, bias=True)
    evals, evecs = np.linalg.eigh(cov)
    order = np.argsort(evals)[::-1]
    return centroid, evecs[:, order].T, evals[order]


def check_extent(points: np.ndarray, min_points: int) -> None:
    """Raise TraitError for too few points or a cloud with no extent."""
    if len(points) < min_points:
        raise TraitError(f"too few points ({len(points)} < {min_points})")
    _, _, var = pca_frame(points)
    if var[0] <= 0:
        raise TraitError("degenerate shape (all points coincide)")


def paper_walk_length(points: np.ndarray, k: int = 10, theta_max: float = np.pi / 2,
                      eps: Optional[float] = None, max_steps: Optional[int] = None,
                      step: Optional[float] = None) -> Tuple[float, np.ndarray]:
    """The paper's greedy KNN walk (s1-s5): (length, base points [M, 3]).

    eps: arrival tolerance at e_t (default 2 x the median neighbour distance); max_steps: M_max
    (default the number of points); step: voxel edge for the down-sampling of s5 (default 3 x the
    median neighbour distance).
    """
    check_extent(points, 3)
    tree = cKDTree(points)
    nn, _ = tree.query(points, k=2)
    spacing = float(np.median(nn[:, 1]))
    eps = 2.0 * spacing if eps is None else eps
    step = 3.0 * spacing if step is None else step
    max_steps = len(points) if max_steps is None else max_steps
    _, axes, _ = pca_frame(points)
    v1 = axes[0]
    proj = points @ v1
    e_s, e_t = int(np.argmin(proj)), int(np.argmax(proj))
    k = min(k + 1, len(points))
    visited = np.zeros(len(points), dtype=bool)
    current = e_s
    visited[current] = True
    path = [current]
    for _ in range(max_steps):
        if np.linalg.norm(points[current] - points[e_t]) <= eps:
            break
        _, idx = tree.query(points[current], k=k)
        idx = np.asarray(idx)[1:]
        idx = idx[~visited[idx]]
        if len(idx) == 0:
            break
        vec = points[idx] - points[current]
        norm = np.linalg.norm(vec, axis=1)
        with np.errstate(invalid="ignore", divide="ignore"):
            theta = np.arccos(np.clip((vec @ v1) / norm, -1.0, 1.0))
        theta[~np.isfinite(theta)] = np.pi
        ok = theta < theta_max
        if ok.any():
            # greedy: of the admissible candidates, the one farthest from the starting point
            cand = idx[ok]
            nxt = int(cand[np.argmax(np.linalg.norm(points[cand] - points[e_s], axis=1))])
        else:
            nxt = int(idx[np.argmin(theta)])
        visited[nxt] = True
        path.append(nxt)
        current = nxt
    base = points[np.array(path)]
    keys = np.floor(base / step).astype(np.int64)
    _, first = np.unique(keys, axis=0, return_index=True)
    base = base[np.sort(first)]  # one base point per voxel, in walk order (s5)
    return float(np.linalg.norm(np.diff(base, axis=0), axis=1).sum()), base


def knn_graph(points: np.ndarray, k: int = 8) -> csr_matrix:
    """Symmetric k-NN distance graph, with components bridged by their closest pairs so it is connected."""
    n = len(points)
    k = min(k + 1, n)
    tree = cKDTree(points)
    dist, idx = tree.query(points, k=k)
    rows = np.repeat(np.arange(n), k - 1)
    cols = idx[:, 1:].reshape(-1)
    vals = np.maximum(dist[:, 1:].reshape(-1), 1e-12)
    extra_r, extra_c, extra_v = [], [], []
    graph = coo_matrix((vals, (rows, cols)), shape=(n, n)).tocsr()
    graph = graph.maximum(graph.T)
    ncomp, comp = connected_components(graph, directed=False)
    while ncomp > 1:
        sizes = np.bincount(comp)
        main = int(np.argmax(sizes))
        inside = np.flatnonzero(comp == main)
        outside = np.flatnonzero(comp != main)
        d, j = cKDTree(points[outside]).query(points[inside], k=1)
        best = int(np.argmin(d))
        a, b = int(inside[best]), int(outside[j[best]])
        extra_r += [a, b]
        extra_c += [b, a]
        extra_v += [max(float(d[best]), 1e-12)] * 2
        bridge = coo_matrix((extra_v, (extra_r, extra_c)), shape=(n, n)).tocsr()
        graph = graph.maximum(bridge)
        ncomp, comp = connected_components(graph, directed=False)
    return graph


@dataclass(frozen=True)
class Centerline:
    """A midrib / axis polyline and the arc-length coordinate of every point (dataset units)."""

    curve: np.ndarray
    """[M, 3] smoothed polyline (bin centroids)."""
    s: np.ndarray
    """[N] arc-length coordinate of each point, 0 at the curve's first vertex, extrapolated past its ends."""
    foot: np.ndarray
    """[N, 3] the point on the (extended) curve closest to each point."""
    tangent: np.ndarray
    """[N, 3] unit tangent of the curve at each foot point."""
    length: float
    """s.max() - s.min() plus the expected gaps between the outermost points and the organ's ends (`end_gaps`)."""


def _smooth(curve: np.ndarray, passes: int = 2) -> np.ndarray:
    out = curve.copy()
    for _ in range(passes):
        if len(out) < 3:
            break
        out[1:-1] = 0.25 * out[:-2] + 0.5 * out[1:-1] + 0.25 * out[2:]
    return out


def _end_direction(curve: np.ndarray, span: float, at_start: bool) -> np.ndarray:
    """Unit direction of the curve's end, fitted over `span` of arc length so a hook of the last bin does not tilt it."""
    pts = curve if not at_start else curve[::-1]
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    back = np.concatenate([[0.0], np.cumsum(seg[::-1])])[::-1]  # arc length from each vertex to the end
    tail = pts[back <= max(span, seg[-1] + 1e-12)]
    if len(tail) < 2:
        tail = pts[-2:]
    _, axes, _ = pca_frame(tail)
    d = axes[0]
    return d if d @ (tail[-1] - tail[0]) >= 0 else -d


def project_to_polyline(points: np.ndarray, curve: np.ndarray, end_span: float = 0.0
                        ) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(s [N], foot [N, 3], tangent [N, 3]) of each point on `curve`, extended along its end directions.

    s is 0 at the curve's first vertex (negative before it). end_span: arc length over which the end
    directions are fitted (0: the end segments).
    """
    seg_len = np.linalg.norm(np.diff(curve, axis=0), axis=1)
    curve = curve[np.concatenate([[True], seg_len > 1e-12])]
    if len(curve) < 2:
        raise TraitError("degenerate shape (midrib of zero length)")
    total = float(np.linalg.norm(np.diff(curve, axis=0), axis=1).sum())
    reach = 10.0 * total + 1.0
    d0 = _end_direction(curve, end_span, at_start=True)  # points away from the start
    d1 = _end_direction(curve, end_span, at_start=False)
    ext = np.vstack([curve[0] + d0 * reach, curve, curve[-1] + d1 * reach])
    starts = ext[:-1]
    seg = np.diff(ext, axis=0)
    seg_len = np.linalg.norm(seg, axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg_len)]) - reach
    best_d = np.full(len(points), np.inf)
    best_s = np.zeros(len(points))
    best_j = np.zeros(len(points), dtype=np.int64)
    best_t = np.zeros(len(points))
    for j in range(len(seg)):  # a loop over segments keeps memory at O(N)
        t = np.clip(((points - starts[j]) @ seg[j]) / seg_len[j] ** 2, 0.0, 1.0)
        d = np.linalg.norm(points - (starts[j] + t[:, None] * seg[j]), axis=1)
        better = d < best_d
        best_d[better] = d[better]
        best_j[better] = j
        best_t[better] = t[better]
        best_s[better] = cum[j] + t[better] * seg_len[j]
    foot = starts[best_j] + best_t[:, None] * seg[best_j]
    tangent = seg[best_j] / seg_len[best_j][:, None]
    # the first extension segment runs towards the curve: s grows along it as well
    return best_s, foot, tangent


def _bin_centroids(points: np.ndarray, coord: np.ndarray, bin_width: float, min_count: int = 3) -> np.ndarray:
    lo, hi = coord.min(), coord.max()
    n_bins = max(2, int(np.ceil((hi - lo) / bin_width)))
    b = np.minimum(((coord - lo) / (hi - lo + 1e-12) * n_bins).astype(np.int64), n_bins - 1)
    counts = np.bincount(b, minlength=n_bins)
    sums = np.zeros((n_bins, 3))
    np.add.at(sums, b, points)
    ok = counts >= min(min_count, counts.max())
    return sums[ok] / counts[ok][:, None]


def geodesic_sweep(graph: csr_matrix) -> Tuple[np.ndarray, np.ndarray]:
    """(geodesic distances from one end of the graph's geodesic diameter, their shortest-path predecessors).

    Double sweep: the node furthest from node 0 is an end of the diameter (exactly so on a tree, closely on an
    organ's k-NN graph); the node furthest from it is the other end.
    """
    end = int(np.argmax(dijkstra(graph, indices=0)))
    return dijkstra(graph, indices=end, return_predecessors=True)


MAIN_BRANCH_RADII = 3.0
"""Points within 3 median path distances of the longest geodesic path belong to the main branch: a stem's
shortest path hugs one side, so its far side lies about 2 radii away (median distance ~1 radius)."""


def main_branch(points: np.ndarray, k: int = 8) -> np.ndarray:
    """The points along a branched organ's longest geodesic path, its side branches left out.

    A rice main tiller's instance holds its culm and the panicle; the centreline's bins, by geodesic distance
    from the base, then hold points of several panicle branches, and their centroids zig-zag between them (the
    demo scene's main tiller read 66.0 cm for its 52.3 cm of culm and rachis; 53.7 cm on this branch). The
    points within MAIN_BRANCH_RADII median distances of the path are kept; an unbranched organ keeps them all.
    The path ends where the organ reaches furthest from its base: a side branch that reaches further than the
    main axis's tip is followed instead (a generated panicle with 6 cm branches near its tip read 9 % long).
    """
    distance, predecessor = geodesic_sweep(knn_graph(points, k))
    path = [int(np.argmax(distance))]
    while predecessor[path[-1]] >= 0:
        path.append(int(predecessor[path[-1]]))
    offset, _ = cKDTree(points[path]).query(points)
    return points[offset <= MAIN_BRANCH_RADII * np.median(offset)]


END_GAP_POINTS = 10
"""`end_gaps` reads each end's gap from the spread of its 11 outermost points along the axis (k = 10; generated clean
leaves: length -2.6 -> -1.8 % signed median). Measured with every end read as a pointed tip: k = 5, 10 and 20 gave
-1.5, -1.5 and -1.2 %, with the real leaves' consistency alike."""


def end_gaps(s: np.ndarray, lateral: np.ndarray, k: int = END_GAP_POINTS) -> Tuple[float, float]:
    """Expected distances (low end, high end) from the outermost axis coordinates `s` [N] to the organ's true ends.

    The outermost point of a sample falls short of the end, and the more so the sparser the sample: a pointed
    leaf tip holds few points near its end, and real maize leaves read 5 % short at a quarter of their points.
    Each end's gap is read from the spread of its k + 1 outermost points along the axis, under two models: a
    square end (a leaf's base, a stem's cut), where the points' density along the axis is even and the gap is
    1 / k of the spread; and a pointed tip, where the blade narrows linearly, the density grows linearly from the
    end, the j-th outermost point lies at t_j ~ c sqrt(Gamma_j) (Gamma_j the j-th arrival of a unit Poisson
    process), and the gap is Gamma(3/2) / (Gamma(k + 3/2) / Gamma(k + 1) - Gamma(3/2)) of it (0.37 for k = 10).
    The models are weighted by how wide the end is: the median `lateral` offset (distance from the axis) of its
    k + 1 points over that of all points, 1 for a square end, near 0 for a point.
    """
    k = min(k, (len(s) - 1) // 2)
    if k < 1:
        return 0.0, 0.0
    half = float(np.exp(gammaln(1.5)))
    pointed = half / (float(np.exp(gammaln(k + 1.5) - gammaln(k + 1.0))) - half)
    order = np.argsort(s)
    overall = max(float(np.median(lateral)), 1e-12)
    gaps = []
    for outer in (order[:k + 1], order[len(s) - 1 - k:]):
        square = float(np.clip(np.median(lateral[outer]) / overall, 0.0, 1.0))
        gaps.append(float(np.ptp(s[outer])) * (square / k + (1.0 - square) * pointed))
    return gaps[0], gaps[1]


def centerline(points: np.ndarray, spacing: float, bin_width: Optional[float] = None, iterations: int = 2,
               k: int = 8) -> Centerline:
    """Midrib / axis of an elongated organ (see module docstring). bin_width defaults to max(3 x spacing, L/200)."""
    check_extent(points, 10)
    da, _ = geodesic_sweep(knn_graph(points, k))
    geodesic = float(da.max())
    if geodesic <= 0:
        raise TraitError("degenerate shape (no extent)")
    width = max(3.0 * spacing, geodesic / 200.0) if bin_width is None else bin_width
    curve = _smooth(_bin_centroids(points, da, width))
    if len(curve) < 2:
        raise TraitError("degenerate shape (midrib has fewer than two points)")
    span = 4.0 * width
    s, foot, tangent = project_to_polyline(points, curve, span)
    for _ in range(iterations):
        # bins within a half-width of either end see the end's shape (a corner, a tip) and would bend
        # the curve's end towards it; the end directions extrapolate over them instead
        # median lateral distance of a uniformly sampled strip is a quarter of its width; bins as
        # wide as the organ keep the projection onto the curve well posed (no lateral wiggles)
        full_width = 4.0 * float(np.median(np.linalg.norm(points - foot, axis=1)))
        trim = max(0.5 * full_width, width)
        inner = (s > s.min() + trim) & (s < s.max() - trim)
        if inner.sum() < 10:
            break
        new_curve = _bin_centroids(points[inner], s[inner], max(width, full_width))
        if len(new_curve) < 2:
            break
        curve = new_curve
        s, foot, tangent = project_to_polyline(points, curve, span)
    gaps = end_gaps(s, np.linalg.norm(points - foot, axis=1))
    return Centerline(curve=curve, s=s, foot=foot, tangent=tangent, length=float(s.max() - s.min() + sum(gaps)))

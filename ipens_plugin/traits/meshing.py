"""Meshing: alpha shapes, hole filling, Loop subdivision, and the areas of each stage.

The paper meshes every organ with a 3D alpha shape, fills holes and Loop-subdivides, and sums
triangle areas. A 3D alpha shape of a thin leaf sampled on one sheet is ill-posed (it either
keeps a sliver-thin double-sided shell or nothing), so sheets are meshed here as a 2D alpha shape
in a chart of the leaf (arc length along the midrib x offset across it, `leaf.py`), with the
alpha test on the triangles' 3D circumradius. Solids (grains, panicles) use the boundary of the 3D
alpha complex (`volume.alpha_solid`), which is closed by construction.

Stages reported: `area_hull` (alpha shape), `area_repaired` (after hole filling), `area`
(after Loop subdivision, which smooths the facets).

Hole filling is our own (`sheet_alpha_mesh`): an interior hole gets back its own Delaunay
triangles of the chart, so the patch lies in the sheet and keeps the mesh manifold. pymeshlab's
`meshing_close_holes` was measured in its place on benchmarks/bench_traits.py (32 leaves, clean
and noisy), with maxholesize 30 edges (its default) and with the perimeter, in edges, of a hole
of 25 % of the area (our limit): the same figures either way, clean leaf area error 1.11 % ->
1.16 % and width 1.49 % -> 1.50 %, and on the noisy pass one leaf of 32 lost every mesh trait
("non-manifold mesh (1 edges shared by more than two triangles)": it patched across a pinched
rim), so that leaf width and area miss their targets. It also selects holes by edge count only,
not by area.
"""

from __future__ import annotations

from typing import Tuple

import numpy as np
from scipy.spatial import Delaunay, QhullError

from ipens_plugin.traits.volume import TraitError


def triangle_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area of each triangle: 0.5 * |(v1 - v2) x (v1 - v3)| (paper eq. for A_triangle)."""
    v1, v2, v3 = (vertices[faces[:, i]] for i in range(3))
    return 0.5 * np.linalg.norm(np.cross(v1 - v2, v1 - v3), axis=1)


def mesh_area(vertices: np.ndarray, faces: np.ndarray) -> float:
    """Sum of triangle areas (A_mesh)."""
    return float(triangle_areas(vertices, faces).sum()) if len(faces) else 0.0


def edge_face_counts(faces: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """(unique undirected edges [E, 2], number of faces on each)."""
    edges = np.sort(faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    return np.unique(edges, axis=0, return_counts=True)


def boundary_length(vertices: np.ndarray, faces: np.ndarray) -> float:
    """Total length of the edges that belong to one triangle only (the mesh's rim)."""
    edges, counts = edge_face_counts(faces)
    rim = edges[counts == 1]
    return float(np.linalg.norm(vertices[rim[:, 0]] - vertices[rim[:, 1]], axis=1).sum()) if len(rim) else 0.0


def check_manifold(faces: np.ndarray) -> None:
    """Raise TraitError when an edge is shared by more than two triangles."""
    if len(faces) == 0:
        raise TraitError("empty mesh")
    _, counts = edge_face_counts(faces)
    bad = int((counts > 2).sum())
    if bad:
        raise TraitError(f"non-manifold mesh ({bad} edges shared by more than two triangles)")


def triangle_circumradius(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """3D circumradius abc / (4 area) of each triangle (inf for degenerate ones)."""
    a = np.linalg.norm(vertices[faces[:, 1]] - vertices[faces[:, 2]], axis=1)
    b = np.linalg.norm(vertices[faces[:, 0]] - vertices[faces[:, 2]], axis=1)
    c = np.linalg.norm(vertices[faces[:, 0]] - vertices[faces[:, 1]], axis=1)
    area = triangle_areas(vertices, faces)
    with np.errstate(divide="ignore", invalid="ignore"):
        r = a * b * c / (4.0 * area)
    r[~np.isfinite(r)] = np.inf
    return r


def sheet_alpha_mesh(vertices: np.ndarray, chart_uv: np.ndarray, alpha: float,
                     max_hole_fraction: float = 0.25) -> Tuple[np.ndarray, np.ndarray]:
    """Alpha-shape mesh of a sheet and its hole-filled version: (faces_alpha, faces_repaired).

    vertices: [N, 3] points; chart_uv: [N, 2] an injective-enough flattening of them; alpha: 3D
    circumradius limit. Delaunay triangles of the chart whose 3D circumradius is below alpha form
    the alpha shape. A connected set of rejected triangles that does not touch the chart's convex
    hull is an interior hole; holes up to `max_hole_fraction` of the alpha-shape area are filled
    by putting their triangles back (their vertices lie on the hole's rim).
    """
    try:
        tri = Delaunay(chart_uv)
    except QhullError as err:
        raise TraitError(f"degenerate shape, chart triangulation failed ({str(err).splitlines()[0]})") from err
    faces = tri.simplices.astype(np.int64)
    # keep counter-clockwise orientation in the chart
    uv = chart_uv[faces]
    cross = (uv[:, 1, 0] - uv[:, 0, 0]) * (uv[:, 2, 1] - uv[:, 0, 1]) - (uv[:, 1, 1] - uv[:, 0, 1]) * (uv[:, 2, 0] - uv[:, 0, 0])
    faces[cross < 0] = faces[cross < 0][:, [0, 2, 1]]
    keep = triangle_circumradius(vertices, faces) <= alpha
    if not keep.any():
        raise TraitError("alpha shape is empty (points too sparse for the alpha radius)")
    areas = triangle_areas(vertices, faces)
    kept_area = areas[keep].sum()
    rejected = np.flatnonzero(~keep)
    fill = np.zeros(len(faces), dtype=bool)
    if len(rejected):
        neighbours = tri.neighbors
        label = -np.ones(len(faces), dtype=np.int64)
        for seed in rejected:
            if label[seed] >= 0:
                continue
            stack, members, touches_hull = [seed], [], False
            label[seed] = seed
            while stack:
                f = stack.pop()
                members.append(f)
                for g in neighbours[f]:
                    if g < 0:
                        touches_hull = True
                    elif not keep[g] and label[g] < 0:
                        label[g] = seed
                        stack.append(g)
            if not touches_hull and areas[members].sum() <= max_hole_fraction * kept_area:
                fill[members] = True
    return faces[keep], faces[keep | fill]


def loop_subdivide(vertices: np.ndarray, faces: np.ndarray, levels: int = 1) -> Tuple[np.ndarray, np.ndarray]:
    """Loop subdivision (Open3D's implementation, with boundary rules): (vertices, faces)."""
    import open3d as o3d

    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(np.asarray(vertices, np.float64)),
                                     o3d.utility.Vector3iVector(np.asarray(faces, np.int32)))
    mesh.remove_unreferenced_vertices()
    # a sheet's alpha shape can pinch at a vertex; Open3D then warns once per edge, and the areas stay right
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        out = mesh.subdivide_loop(number_of_iterations=levels)
    return np.asarray(out.vertices), np.asarray(out.triangles)

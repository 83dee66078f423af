"""Single procedural organs (leaf, grain, wheat spike, stem) with their true traits.

Every builder takes a `numpy.random.Generator` (and the species where it matters) and
returns an `OrganMesh`: triangle mesh in centimetres plus the traits a perfect
measurement would give (docs/formats.md §5 keys):

- `make_leaf(rng, species, base=..., azimuth=...)`: a ribbon along a curved, drooping,
  slightly twisted midrib, width tapering to a pointed tip. Traits: `length` (midrib arc
  length), `width` (maximal width across the blade), `area` (one-sided area of the mesh).
- `make_grain(rng, centre=..., axis=...)`: an ellipsoid of about 7 x 3 x 2 mm (semi-axes
  a >= b >= c). Trait: `volume` = 4/3 pi a b c; the tessellation is rescaled so the closed
  mesh encloses exactly that volume.
- `make_spike(rng, base=..., direction=...)`: a compact wheat spike, a closed mesh with
  spikelet bumps. Trait: `volume` of the closed mesh (signed-tetrahedron sum).
- `make_stem(rng, species, base=..., direction=..., length=...)`: a thin tapered tube
  along a gently bent axis. Trait: `length` (axis arc length).
- `make_tube(axis_points, radii)`: the tube builder behind stems and panicle branches.

Helpers: `mesh_area`, `mesh_volume`, `merge_meshes`, and
`sample_surface(meshes, instance_ids, rng, ...)`, which draws area-uniform surface points
labelled by instance (at least `min_points` per mesh), for ground-truth point clouds.

Example (the traits benchmark):
    rng = np.random.default_rng(0)
    leaves = [make_leaf(rng, "rice") for _ in range(30)]
    pts, inst, _ = sample_surface([l.vertices for l in leaves], [l.faces for l in leaves],
                                  list(range(1, 31)), rng, n_points=60000)
    truth = [l.traits["area"] for l in leaves]
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Dict, Optional, Sequence, Tuple

import numpy as np

Species = str
SPECIES = ("rice", "wheat")

Z_UP = np.array([0.0, 0.0, 1.0])


@dataclass
class OrganMesh:
    """One organ: a triangle mesh in cm (dataset frame) and its true traits."""

    label: str
    """'grain', 'panicle', 'leaf' or 'stem'."""
    vertices: np.ndarray
    """[V, 3] float64 in cm."""
    faces: np.ndarray
    """[F, 3] int64 vertex indices."""
    traits: Dict[str, float] = field(default_factory=dict)
    """True traits in cm, cm^2, cm^3 (`length`, `width`, `area`, `volume`)."""
    axis: Optional[np.ndarray] = None
    """[K, 3] centre line (midrib for a leaf, axis for a stem or spike), when it has one."""


def check_species(species: str) -> str:
    if species not in SPECIES:
        raise ValueError(f"species must be one of {SPECIES}, got {species!r}")
    return species


def unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def polyline_length(points: np.ndarray) -> float:
    """Arc length of a polyline [K, 3]."""
    return float(np.linalg.norm(np.diff(points, axis=0), axis=1).sum())


def mesh_area(vertices: np.ndarray, faces: np.ndarray) -> float:
    """Total triangle area (one side)."""
    a, b, c = (vertices[faces[:, k]] for k in range(3))
    return float(0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1).sum())


def mesh_volume(vertices: np.ndarray, faces: np.ndarray) -> float:
    """Enclosed volume of a closed, consistently oriented mesh (absolute signed-tetra sum)."""
    a, b, c = (vertices[faces[:, k]] for k in range(3))
    return float(abs(np.einsum("ij,ij->i", a, np.cross(b, c)).sum()) / 6.0)


def merge_meshes(meshes: Sequence[Tuple[np.ndarray, np.ndarray]]) -> Tuple[np.ndarray, np.ndarray]:
    """Concatenate (vertices, faces) pairs into one mesh."""
    verts, faces, offset = [], [], 0
    for v, f in meshes:
        verts.append(v)
        faces.append(f + offset)
        offset += len(v)
    return np.concatenate(verts), np.concatenate(faces).astype(np.int64)


def frames_along(points: np.ndarray, first_normal: Optional[np.ndarray] = None) -> Tuple[np.ndarray, ...]:
    """Tangents and rotation-minimising normals/binormals along a polyline [K, 3]."""
    tangents = unit(np.gradient(points, axis=0))
    normals = np.zeros_like(points)
    n = first_normal if first_normal is not None else np.cross(tangents[0], [0.0, 0.0, 1.0])
    if np.linalg.norm(n) < 1e-6:
        n = np.cross(tangents[0], [1.0, 0.0, 0.0])
    for k, t in enumerate(tangents):
        n = n - np.dot(n, t) * t
        n = n / np.linalg.norm(n)
        normals[k] = n
    return tangents, normals, np.cross(tangents, normals)


def make_tube(axis_points: np.ndarray, radii: np.ndarray, sides: int = 8, cap: bool = True) -> Tuple[np.ndarray, np.ndarray]:
    """Tube of `sides` facets along `axis_points` [K, 3] with per-point `radii` [K]; capped ends."""
    t, n, b = frames_along(axis_points)
    angles = np.linspace(0.0, 2 * np.pi, sides, endpoint=False)
    ring = np.cos(angles)[None, :, None] * n[:, None, :] + np.sin(angles)[None, :, None] * b[:, None, :]
    verts = (axis_points[:, None, :] + radii[:, None, None] * ring).reshape(-1, 3)
    k = len(axis_points)
    i = np.arange(k - 1)[:, None] * sides
    j = np.arange(sides)[None, :]
    j1 = (j + 1) % sides
    a, bb, c, d = i + j, i + j1, i + sides + j, i + sides + j1
    faces = np.concatenate([np.stack([a, bb, d], -1).reshape(-1, 3), np.stack([a, d, c], -1).reshape(-1, 3)])
    if cap:
        start, end = len(verts), len(verts) + 1
        verts = np.concatenate([verts, axis_points[:1], axis_points[-1:]])
        jj = np.arange(sides)
        faces = np.concatenate([
            faces,
            np.stack([np.full(sides, start), (jj + 1) % sides, jj], -1),
            np.stack([np.full(sides, end), (k - 1) * sides + jj, (k - 1) * sides + (jj + 1) % sides], -1),
        ])
    return verts, faces.astype(np.int64)


def bent_axis(base: np.ndarray, direction: np.ndarray, bend_towards: np.ndarray, total_bend_rad: float,
              length: float, n: int = 64) -> np.ndarray:
    """[n, 3] planar arc: starts at `base` along `direction`, turns by `total_bend_rad` towards `bend_towards`."""
    d0 = unit(np.asarray(direction, dtype=np.float64))
    side = np.asarray(bend_towards, dtype=np.float64)
    side = side - np.dot(side, d0) * d0
    side = unit(side) if np.linalg.norm(side) > 1e-9 else unit(np.cross(d0, [1.0, 0.0, 0.0]))
    s = np.linspace(0.0, length, n)
    theta = total_bend_rad * s / max(length, 1e-9)
    dirs = np.cos(theta)[:, None] * d0 + np.sin(theta)[:, None] * side
    ds = np.diff(s)
    mid = 0.5 * (dirs[1:] + dirs[:-1])
    steps = unit(mid) * ds[:, None]
    return np.asarray(base, dtype=np.float64) + np.concatenate([np.zeros((1, 3)), np.cumsum(steps, axis=0)])


def _leaf_profile_raw(t: np.ndarray) -> np.ndarray:
    ramp = 0.45 + 0.55 * np.sin(0.5 * np.pi * np.clip(t / 0.3, 0.0, 1.0))
    return ramp * np.power(np.clip(1.0 - t, 0.0, 1.0), 0.6)


_LEAF_PROFILE_MAX = float(_leaf_profile_raw(np.linspace(0.0, 1.0, 4001)).max())


def _leaf_profile(t: np.ndarray) -> np.ndarray:
    """Relative half-width along the blade (t = s / length): widest (1) near a third, zero at the tip."""
    return _leaf_profile_raw(t) / _LEAF_PROFILE_MAX


LEAF_SHAPE = {
    # length cm, max width cm, initial elevation deg, total droop deg, twist deg
    "rice": dict(length=(18.0, 32.0), width=(0.9, 1.3), elevation=(45.0, 75.0), droop=(50.0, 110.0), twist=(20.0, 80.0)),
    "wheat": dict(length=(12.0, 22.0), width=(0.5, 0.8), elevation=(40.0, 70.0), droop=(35.0, 80.0), twist=(15.0, 60.0)),
}


def make_leaf(
    rng: np.random.Generator,
    species: Species = "rice",
    base: Sequence[float] = (0.0, 0.0, 0.0),
    azimuth: Optional[float] = None,
    length: Optional[float] = None,
    width: Optional[float] = None,
    droop_deg: Optional[float] = None,
    min_z: Optional[float] = None,
    segments: int = 72,
) -> OrganMesh:
    """A leaf blade starting at `base` (cm), heading out along `azimuth` (rad) and drooping.

    The midrib turns from an elevation above horizontal down by `droop_deg` while its
    heading drifts slightly; the cross-section is straight, perpendicular to the midrib,
    and twists about it. If `min_z` is given, the droop is reduced until the blade stays
    above that height (so leaves do not pierce the pot or soil).
    """
    shape = LEAF_SHAPE[check_species(species)]
    length = float(length if length is not None else rng.uniform(*shape["length"]))
    width = float(width if width is not None else rng.uniform(*shape["width"]))
    azimuth = float(azimuth if azimuth is not None else rng.uniform(0.0, 2 * np.pi))
    elevation = np.radians(rng.uniform(*shape["elevation"]))
    droop = np.radians(droop_deg if droop_deg is not None else rng.uniform(*shape["droop"]))
    drift = np.radians(rng.uniform(-15.0, 15.0))
    twist = np.radians(rng.uniform(*shape["twist"])) * rng.choice([-1.0, 1.0])
    base = np.asarray(base, dtype=np.float64)
    s = np.linspace(0.0, length, segments + 1)
    t = s / length
    for _ in range(12):
        phi = azimuth + drift * t
        beta = elevation - droop * t ** 1.3
        heading = np.stack([np.cos(phi), np.sin(phi), np.zeros_like(phi)], -1)
        dirs = np.cos(beta)[:, None] * heading + np.sin(beta)[:, None] * Z_UP
        steps = unit(0.5 * (dirs[1:] + dirs[:-1])) * np.diff(s)[:, None]
        midrib = base + np.concatenate([np.zeros((1, 3)), np.cumsum(steps, axis=0)])
        if min_z is None or midrib[:, 2].min() >= min_z:
            break
        droop *= 0.8
    across0 = np.stack([-np.sin(phi), np.cos(phi), np.zeros_like(phi)], -1)
    tau = twist * t
    across = np.cos(tau)[:, None] * across0 + np.sin(tau)[:, None] * np.cross(dirs, across0)
    half = 0.5 * width * _leaf_profile(t)
    u = np.array([-1.0, -0.5, 0.0, 0.5, 1.0])
    verts = (midrib[:, None, :] + (half[:, None] * u[None, :])[..., None] * across[:, None, :]).reshape(-1, 3)
    nu = len(u)
    i = np.arange(segments)[:, None] * nu
    j = np.arange(nu - 1)[None, :]
    a, b, c, d = i + j, i + j + 1, i + nu + j, i + nu + j + 1
    faces = np.concatenate([np.stack([a, b, d], -1).reshape(-1, 3), np.stack([a, d, c], -1).reshape(-1, 3)])
    chords = np.linalg.norm(verts.reshape(-1, nu, 3)[:, -1] - verts.reshape(-1, nu, 3)[:, 0], axis=1)
    traits = {
        "length": polyline_length(midrib),
        "width": float(chords.max()),
        "area": mesh_area(verts, faces),
    }
    return OrganMesh("leaf", verts, faces.astype(np.int64), traits, axis=midrib)


def ellipsoid_mesh(semi_axes: Sequence[float], n_lon: int = 16, n_lat: int = 10) -> Tuple[np.ndarray, np.ndarray]:
    """Closed, outward-oriented UV ellipsoid centred at 0 with semi-axes along x, y, z."""
    a, b, c = semi_axes
    lat = np.linspace(0.0, np.pi, n_lat + 1)[1:-1]
    lon = np.linspace(0.0, 2 * np.pi, n_lon, endpoint=False)
    ring = np.stack([
        np.cos(lat)[:, None] * np.ones_like(lon)[None, :],
        np.sin(lat)[:, None] * np.cos(lon)[None, :],
        np.sin(lat)[:, None] * np.sin(lon)[None, :],
    ], -1).reshape(-1, 3)
    verts = np.concatenate([[[1.0, 0.0, 0.0]], ring, [[-1.0, 0.0, 0.0]]]) * np.array([a, b, c])
    return verts, orient_outward(verts, closed_grid_faces(n_lat - 1, n_lon))


def orient_outward(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Faces of a closed, consistently wound mesh, flipped if needed so normals point outward."""
    a, b, c = (vertices[faces[:, k]] for k in range(3))
    signed = np.einsum("ij,ij->i", a - vertices.mean(axis=0), np.cross(b - a, c - a)).sum()
    return faces[:, [0, 2, 1]] if signed < 0 else faces


def closed_grid_faces(n_rings: int, n_around: int) -> np.ndarray:
    """Faces of a pole + rings + pole vertex layout (vertex 0 and last are poles)."""
    last = 1 + n_rings * n_around
    j = np.arange(n_around)
    j1 = (j + 1) % n_around
    faces = [np.stack([np.zeros(n_around, dtype=np.int64), 1 + j1, 1 + j], -1)]
    for r in range(n_rings - 1):
        a, b = 1 + r * n_around + j, 1 + r * n_around + j1
        c, d = a + n_around, b + n_around
        faces += [np.stack([a, b, d], -1), np.stack([a, d, c], -1)]
    r = n_rings - 1
    faces.append(np.stack([np.full(n_around, last), 1 + r * n_around + j, 1 + r * n_around + j1], -1))
    faces = np.concatenate(faces).astype(np.int64)
    return faces


def _frame_from_axis(axis: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """3x3 rotation whose first column is `axis`, the others random about it."""
    x = unit(np.asarray(axis, dtype=np.float64))
    helper = np.array([0.0, 0.0, 1.0]) if abs(x[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    y = unit(np.cross(x, helper))
    z = np.cross(x, y)
    roll = rng.uniform(0.0, 2 * np.pi)
    y, z = np.cos(roll) * y + np.sin(roll) * z, -np.sin(roll) * y + np.cos(roll) * z
    return np.stack([x, y, z], axis=1)


def make_grain(
    rng: np.random.Generator,
    centre: Sequence[float] = (0.0, 0.0, 0.0),
    axis: Sequence[float] = (1.0, 0.0, 0.0),
    size_cm: Tuple[float, float, float] = (0.7, 0.3, 0.2),
) -> OrganMesh:
    """A rice grain: ellipsoid of full axes ~`size_cm` (+-8 %), long axis along `axis`."""
    semi = np.asarray(size_cm, dtype=np.float64) / 2.0 * rng.uniform(0.92, 1.08, size=3)
    semi = np.sort(semi)[::-1]
    verts, faces = ellipsoid_mesh(semi)
    target = 4.0 / 3.0 * np.pi * float(np.prod(semi))
    verts = verts * (target / mesh_volume(verts, faces)) ** (1.0 / 3.0)
    rot = _frame_from_axis(np.asarray(axis), rng)
    verts = verts @ rot.T + np.asarray(centre, dtype=np.float64)
    traits = {"volume": target}
    return OrganMesh("grain", verts, faces, traits, axis=np.stack([centre, np.asarray(centre) + semi[0] * rot[:, 0]]))


def make_spike(
    rng: np.random.Generator,
    base: Sequence[float] = (0.0, 0.0, 0.0),
    direction: Sequence[float] = (0.0, 0.0, 1.0),
    length: Optional[float] = None,
    n_along: int = 48,
    n_around: int = 16,
) -> OrganMesh:
    """A compact wheat spike: closed spindle with alternating spikelet bumps, from `base` along `direction`."""
    length = float(length if length is not None else rng.uniform(6.0, 9.0))
    half_w = rng.uniform(0.55, 0.7)
    half_t = rng.uniform(0.38, 0.48)
    n_spikelets = int(rng.integers(14, 20))
    nod = np.radians(rng.uniform(5.0, 20.0))
    d = unit(np.asarray(direction, dtype=np.float64))
    bend = unit(np.cross(d, [0.0, 0.0, 1.0]) if abs(d[2]) < 0.99 else np.array([1.0, 0.0, 0.0]))
    bend_dir = np.cross(bend, d) * rng.choice([-1.0, 1.0])
    axis = bent_axis(np.asarray(base, dtype=np.float64), d, bend_dir, nod, length, n_along + 1)
    t_axis, n_axis, b_axis = frames_along(axis)
    t = np.linspace(0.0, 1.0, n_along + 1)[1:-1]
    idx = np.arange(1, n_along)
    envelope = np.power(np.sin(np.pi * np.clip(t, 0, 1)), 0.45) * (1.0 - 0.25 * t)
    theta = np.linspace(0.0, 2 * np.pi, n_around, endpoint=False)
    phase = 2 * np.pi * n_spikelets * t
    bump_a = 1.0 + 0.12 * np.maximum(0.0, np.sin(phase))[:, None] * (np.cos(theta)[None, :] > 0)
    bump_b = 1.0 + 0.12 * np.maximum(0.0, -np.sin(phase))[:, None] * (np.cos(theta)[None, :] <= 0)
    radial_w = half_w * envelope[:, None] * bump_a * bump_b
    radial_t = half_t * envelope[:, None] * np.ones_like(theta)[None, :]
    ring = (axis[idx][:, None, :]
            + (radial_w * np.cos(theta)[None, :])[..., None] * n_axis[idx][:, None, :]
            + (radial_t * np.sin(theta)[None, :])[..., None] * b_axis[idx][:, None, :])
    verts = np.concatenate([axis[:1], ring.reshape(-1, 3), axis[-1:]])
    faces = closed_grid_faces(len(idx), n_around)
    faces = orient_outward(verts, faces)
    traits = {"volume": mesh_volume(verts, faces)}
    return OrganMesh("panicle", verts, faces, traits, axis=axis)


STEM_SHAPE = {
    # base radius cm, tip radius cm
    "rice": dict(radius=(0.22, 0.3), tip=0.55),
    "wheat": dict(radius=(0.2, 0.27), tip=0.6),
}


def make_stem(
    rng: np.random.Generator,
    species: Species = "rice",
    base: Sequence[float] = (0.0, 0.0, 0.0),
    direction: Sequence[float] = (0.0, 0.0, 1.0),
    length: Optional[float] = None,
    bend_deg: Optional[float] = None,
    n: int = 64,
) -> OrganMesh:
    """A culm: tapered 8-sided tube from `base` along a gently bent axis. Trait: `length` (axis arc length)."""
    shape = STEM_SHAPE[check_species(species)]
    length = float(length if length is not None else rng.uniform(35.0, 55.0))
    bend = np.radians(bend_deg if bend_deg is not None else rng.uniform(2.0, 10.0))
    d = unit(np.asarray(direction, dtype=np.float64))
    outward = np.array([d[0], d[1], 0.0])
    if np.linalg.norm(outward) < 1e-6:
        a = rng.uniform(0, 2 * np.pi)
        outward = np.array([np.cos(a), np.sin(a), 0.0])
    axis = bent_axis(np.asarray(base, dtype=np.float64), d, outward, bend, length, n)
    r0 = rng.uniform(*shape["radius"])
    radii = r0 * (1.0 - (1.0 - shape["tip"]) * np.linspace(0.0, 1.0, n))
    verts, faces = make_tube(axis, radii)
    return OrganMesh("stem", verts, faces, {"length": polyline_length(axis)}, axis=axis)


def sample_surface(
    vertices: Sequence[np.ndarray],
    faces: Sequence[np.ndarray],
    instance_ids: Sequence[int],
    rng: np.random.Generator,
    n_points: int = 200_000,
    min_points: Sequence[int] | int = 60,
) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Area-uniform points on several meshes, labelled by instance.

    Points are spread over all meshes with one density (`n_points` in total) and each
    mesh gets at least its `min_points`. Returns (points [N, 3] float64, instance [N]
    int32, (mesh index, face index) [N, 2] int64 for looking up colours or normals).
    """
    mins = [int(min_points)] * len(vertices) if np.isscalar(min_points) else [int(m) for m in min_points]
    areas = [mesh_area(v, f) for v, f in zip(vertices, faces)]
    density = n_points / max(sum(areas), 1e-12)
    out_p, out_i, out_src = [], [], []
    for k, (v, f, iid) in enumerate(zip(vertices, faces, instance_ids)):
        count = max(int(round(areas[k] * density)), mins[k])
        a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
        tri_area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
        if tri_area.sum() <= 0:
            continue
        tri = rng.choice(len(f), size=count, p=tri_area / tri_area.sum())
        r1, r2 = rng.random(count), rng.random(count)
        flip = r1 + r2 > 1.0
        r1[flip], r2[flip] = 1.0 - r1[flip], 1.0 - r2[flip]
        p = a[tri] + r1[:, None] * (b[tri] - a[tri]) + r2[:, None] * (c[tri] - a[tri])
        out_p.append(p)
        out_i.append(np.full(count, iid, dtype=np.int32))
        out_src.append(np.stack([np.full(count, k), tri], -1))
    return np.concatenate(out_p), np.concatenate(out_i), np.concatenate(out_src).astype(np.int64)

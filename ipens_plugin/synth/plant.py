"""A whole potted rice or wheat plant: organs as instances, plus the pot and soil.

World frame: z up, centimetres, pot standing on the floor at the origin. `build_plant`
assigns instance ids 1..N in a fixed order (stems, leaves, then grains or spikes) and
keeps every organ's true traits; pot and soil are instance 0 (background).

Rice: 3-5 tillers; each has 2-3 leaves; the main tiller carries a drooping panicle whose
rachis and branches are part of that tiller's stem instance and whose 30-60 grains are
instances of their own. The stem's `length` is its whole axis (culm plus rachis);
`culm_length` is the culm alone. Wheat: 3-5 tillers, narrower leaves, one compact spike
(class `panicle`) on top of every culm; the stem's `length` is the culm.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Dict, List, Tuple

import numpy as np

from ipens_plugin.synth import organs as og

POT_HEIGHT_CM = 14.0
POT_TOP_RADIUS_CM = 9.0
POT_BOTTOM_RADIUS_CM = 7.0
SOIL_Z_CM = 12.5
GRAINS_PER_PANICLE = (30, 60)

ALBEDO = {
    "rice": {"leaf": (0.26, 0.50, 0.15), "stem": (0.50, 0.63, 0.30), "grain": (0.82, 0.67, 0.32)},
    "wheat": {"leaf": (0.30, 0.53, 0.19), "stem": (0.56, 0.66, 0.33), "panicle": (0.74, 0.70, 0.38)},
}
POT_ALBEDO = (0.20, 0.20, 0.23)
SOIL_ALBEDO = (0.33, 0.24, 0.16)


@dataclass
class PlantOrgan:
    """One instance of the plant."""

    instance_id: int
    mesh: og.OrganMesh
    albedo: Tuple[float, float, float]
    tiller: int
    parts: List[Tuple[np.ndarray, np.ndarray]] = field(default_factory=list)
    """Extra geometry of the same instance (panicle rachis and branches of a rice stem)."""

    @property
    def label(self) -> str:
        return self.mesh.label

    def geometry(self) -> Tuple[np.ndarray, np.ndarray]:
        """All of this instance's triangles as one mesh."""
        return og.merge_meshes([(self.mesh.vertices, self.mesh.faces)] + list(self.parts))


@dataclass
class Plant:
    species: str
    organs: List[PlantOrgan]
    props: List[Tuple[np.ndarray, np.ndarray, Tuple[float, float, float]]]
    """Background geometry (instance 0): pot and soil as (vertices, faces, albedo)."""

    def instances(self) -> List[Dict]:
        """The `instances` list of gt/instances.json."""
        return [
            {"id": o.instance_id, "class": o.label, "tiller": o.tiller,
             "traits": {k: round(float(v), 6) for k, v in o.mesh.traits.items()}}
            for o in self.organs
        ]

    def plant_vertices(self) -> np.ndarray:
        return np.concatenate([o.geometry()[0] for o in self.organs])

    @property
    def height_cm(self) -> float:
        """Top of the plant above the soil surface."""
        return float(self.plant_vertices()[:, 2].max() - SOIL_Z_CM)


def _jitter(rng: np.random.Generator, colour: Tuple[float, float, float], amount: float = 0.08) -> Tuple[float, ...]:
    scale = rng.uniform(1.0 - amount, 1.0 + amount) * rng.uniform(1.0 - amount / 2, 1.0 + amount / 2, size=3)
    return tuple(float(c) for c in np.clip(np.asarray(colour) * scale, 0.0, 1.0))


def pot_and_soil(rng: np.random.Generator) -> List[Tuple[np.ndarray, np.ndarray, Tuple[float, float, float]]]:
    """Frustum pot with a rim and inner wall, and a slightly uneven soil disc."""
    sides = 40
    outer = og.make_tube(np.array([[0.0, 0.0, 0.0], [0.0, 0.0, POT_HEIGHT_CM]]),
                         np.array([POT_BOTTOM_RADIUS_CM, POT_TOP_RADIUS_CM]), sides=sides, cap=False)
    inner_r = POT_TOP_RADIUS_CM - 0.5
    rim = _annulus(POT_TOP_RADIUS_CM, inner_r, POT_HEIGHT_CM, sides)
    inner = og.make_tube(np.array([[0.0, 0.0, SOIL_Z_CM - 0.3], [0.0, 0.0, POT_HEIGHT_CM]]),
                         np.array([inner_r - 0.1, inner_r]), sides=sides, cap=False)
    pot = og.merge_meshes([outer, rim, inner])
    rings, around = 8, sides
    radius = np.linspace(0.0, inner_r - 0.05, rings + 1)[1:]
    ang = np.linspace(0.0, 2 * np.pi, around, endpoint=False)
    xy = np.stack([radius[:, None] * np.cos(ang)[None], radius[:, None] * np.sin(ang)[None]], -1).reshape(-1, 2)
    bumps = SOIL_Z_CM + 0.12 * rng.standard_normal(len(xy)).clip(-2.0, 2.0)
    soil_v = np.concatenate([[[0.0, 0.0, SOIL_Z_CM]], np.column_stack([xy, bumps])])
    soil_f = og.closed_grid_faces(rings, around)[: -around]  # pole + rings, no far pole
    return [(pot[0], pot[1], POT_ALBEDO), (soil_v, soil_f, SOIL_ALBEDO)]


def _annulus(r_out: float, r_in: float, z: float, sides: int) -> Tuple[np.ndarray, np.ndarray]:
    ang = np.linspace(0.0, 2 * np.pi, sides, endpoint=False)
    verts = np.concatenate([np.stack([r * np.cos(ang), r * np.sin(ang), np.full(sides, z)], -1) for r in (r_out, r_in)])
    j = np.arange(sides)
    j1 = (j + 1) % sides
    faces = np.concatenate([np.stack([j, j1, sides + j1], -1), np.stack([j, sides + j1, sides + j], -1)])
    return verts, faces.astype(np.int64)


def _rice_panicle(rng: np.random.Generator, culm: og.OrganMesh) -> Tuple[List, List[og.OrganMesh], float]:
    """Rachis + branches (stem parts) and grains of a drooping rice panicle; returns rachis length too."""
    tip = culm.axis[-1]
    tangent = og.unit(culm.axis[-1] - culm.axis[-4])
    heading = rng.uniform(0, 2 * np.pi)
    rachis_len = rng.uniform(14.0, 20.0)
    rachis = og.bent_axis(tip, tangent, np.array([np.cos(heading), np.sin(heading), 0.0]),
                          np.radians(rng.uniform(130.0, 165.0)), rachis_len, 48)
    parts = [og.make_tube(rachis, np.linspace(0.09, 0.05, len(rachis)), sides=6)]
    t_r, n_r, b_r = og.frames_along(rachis)
    n_branches = int(rng.integers(7, 11))
    fractions = np.sort(rng.uniform(0.1, 0.95, n_branches))
    base_len = (2.5 + 4.5 * (1.0 - fractions)) * rng.uniform(0.8, 1.2, n_branches)
    spacing = 0.55
    grains: List[og.OrganMesh] = []
    target = int(rng.integers(34, 59))
    share = base_len / base_len.sum() * target
    counts = np.floor(share).astype(int)
    counts[np.argsort(share - counts)[::-1][: target - counts.sum()]] += 1
    for j, frac in enumerate(fractions):
        k = int(round(frac * (len(rachis) - 1)))
        psi = j * 2.39996
        side = np.cos(psi) * n_r[k] + np.sin(psi) * b_r[k]
        alpha = np.radians(rng.uniform(15.0, 30.0))
        direction = np.cos(alpha) * t_r[k] + np.sin(alpha) * side
        length = max(base_len[j], 0.5 + spacing * counts[j])
        branch = og.bent_axis(rachis[k], direction, np.array([0.0, 0.0, -1.0]),
                              np.radians(rng.uniform(30.0, 60.0)), length, 24)
        parts.append(og.make_tube(branch, np.full(len(branch), 0.04), sides=5))
        t_b, n_b, b_b = og.frames_along(branch)
        cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(branch, axis=0), axis=1))])
        for g in range(counts[j]):
            s = length - 0.35 - spacing * g
            i = int(np.clip(np.searchsorted(cum, s), 0, len(branch) - 1))
            sign = 1.0 if g % 2 == 0 else -1.0
            roll = rng.uniform(-0.4, 0.4)
            out = sign * (np.cos(roll) * n_b[i] + np.sin(roll) * b_b[i])
            axis = og.unit(t_b[i] + 0.3 * out)
            centre = branch[i] + 0.2 * out + 0.1 * t_b[i]
            grains.append(og.make_grain(rng, centre=centre, axis=axis))
    kept: List[og.OrganMesh] = []
    centres: List[np.ndarray] = []
    for grain in grains:
        c = grain.vertices.mean(axis=0)
        if all(np.linalg.norm(c - other) >= 0.38 for other in centres):
            kept.append(grain)
            centres.append(c)
    return parts, kept, og.polyline_length(rachis)


def build_plant(species: str, rng: np.random.Generator) -> Plant:
    """A random potted plant of `species` ('rice' or 'wheat'); deterministic for the generator's state."""
    og.check_species(species)
    n_tillers = int(rng.integers(3, 6))
    main_len = rng.uniform(32.0, 44.0) if species == "rice" else rng.uniform(34.0, 46.0)
    base_heading = rng.uniform(0, 2 * np.pi)
    stems: List[PlantOrgan] = []
    leaves: List[PlantOrgan] = []
    heads: List[PlantOrgan] = []
    leaf_floor = POT_HEIGHT_CM + 1.5
    for t in range(n_tillers):
        heading = base_heading + 2 * np.pi * t / n_tillers + rng.uniform(-0.3, 0.3)
        radial = np.array([np.cos(heading), np.sin(heading), 0.0])
        base = np.array([0.0, 0.0, SOIL_Z_CM - 0.5]) + (0.0 if t == 0 else rng.uniform(0.6, 1.6)) * radial
        tilt = np.radians(rng.uniform(1.0, 4.0) if t == 0 else rng.uniform(7.0, 18.0))
        direction = np.cos(tilt) * og.Z_UP + np.sin(tilt) * radial
        scale = 1.0 if t == 0 else (rng.uniform(0.6, 0.88) if species == "rice" else rng.uniform(0.82, 0.97))
        stem = og.make_stem(rng, species, base=base, direction=direction, length=main_len * scale)
        stem_organ = PlantOrgan(0, stem, _jitter(rng, ALBEDO[species]["stem"]), t)
        stems.append(stem_organ)
        n_leaves = int(rng.integers(2, 4) if species == "rice" else rng.integers(3, 5))
        nodes = np.sort(rng.uniform(0.18, 0.8, n_leaves))
        first_side = rng.uniform(-0.6, 0.6)
        for k, frac in enumerate(nodes):
            i = int(round(frac * (len(stem.axis) - 1)))
            azimuth = heading + first_side + np.pi * k + rng.uniform(-0.5, 0.5)
            out = np.array([np.cos(azimuth), np.sin(azimuth), 0.0])
            leaf = og.make_leaf(rng, species, base=stem.axis[i] + 0.2 * out, azimuth=azimuth, min_z=leaf_floor)
            leaves.append(PlantOrgan(0, leaf, _jitter(rng, ALBEDO[species]["leaf"]), t))
        if species == "rice" and t == 0:
            for _ in range(10):  # collisions may drop grains: keep the count in the promised range
                parts, grains, rachis_len = _rice_panicle(rng, stem)
                if GRAINS_PER_PANICLE[0] <= len(grains) <= GRAINS_PER_PANICLE[1]:
                    break
            stem_organ.parts = parts
            stem.traits = {"length": stem.traits["length"] + rachis_len, "culm_length": stem.traits["length"]}
            heads += [PlantOrgan(0, g, _jitter(rng, ALBEDO[species]["grain"], 0.06), t) for g in grains]
        elif species == "wheat":
            tangent = og.unit(stem.axis[-1] - stem.axis[-4])
            spike = og.make_spike(rng, base=stem.axis[-1], direction=tangent)
            heads.append(PlantOrgan(0, spike, _jitter(rng, ALBEDO[species]["panicle"], 0.06), t))
    organs = stems + leaves + heads
    for k, organ in enumerate(organs, start=1):
        organ.instance_id = k
    return Plant(species=species, organs=organs, props=pot_and_soil(rng))

"""Trait rows per organ (rules from the label) and the trait table (docs/formats.md §5).

Rules (label, case-insensitive; a few synonyms accepted):
- grain: `volume` = the maximum-likelihood ellipsoid of all finite points under isotropic noise
  (`volume_ellipsoid`, `shape.fit_ellipsoid_noisy`, with its `noise_sigma`) when its moments fit
  within ELLIPSOID_MAX_MISFIT or chance, else the alpha-complex solid (`volume_alpha`). A rice grain is close to an
  ellipsoid, and the fit takes the noise out, while any solid around jittered points inflates by the
  jitter (1 mm is half a grain's thickness). In `traits_rows` the noise sigma is the plant's (`plant_noise`):
  its grains' joint one where enough grains fix it, else the median of its leaves', held fixed in the fit; the
  grain fits its own only where neither gave one or the plant's is below the fit's resolution (a clean
  cloud). Under the plant's noise its grains are fitted together (`shape.fit_plant_grains`): their axis ratios
  are drawn to the plant's mean shape, each keeping its own size. `note` says which.
- panicle (spike, ear): `volume` = the alpha-complex solid of the points after quadric MLS
  projection (`preprocess.project_to_local_quadrics`); `volume_alpha` is the solid without it.
- grain, panicle extras: `volume_voxels` (paper), `volume_hull` (convex hull) and the surface's
  `area_hull`/`area_repaired`/`area`.
- leaf (blade): `length` (the midrib centreline), `area` and `width` by the first method of
  `leaf_surface` that handles the leaf (`method`: the paper's chart mesh and ARAP flattening, the
  midrib chart alone, or Open3D ball pivoting; a fallback says why in `note`), with their
  `confidence`, the paper's three area stages `area_hull`, `area_repaired`, `area_subdivided`,
  `length_walk` (paper's greedy walk), `width_max_raw` (paper's plain maximum), `arap_energy`, and
  the mesh-rim estimates `width_mesh`, `area_mesh`. The leaf's points are first moved onto local
  quadrics over a patch that grows with the noise (`leaf_surface.smooth_sheet`); a leaf whose sections curl
  tighter than CURL_REFINE_VOXELS voxel edges is measured again at a finer voxel, and `note` says so.
- stem (culm, tiller): `length`, with `length_walk`.
- anything else: the generic figures `volume`, `area` (closed surface) and `length` (axis).
Every figure that cannot be computed is left empty and the `note` column says why.
"""

from __future__ import annotations

import os
import sys
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Callable, Dict, List, Optional

import numpy as np
from threadpoolctl import threadpool_limits
from tqdm import tqdm

from ipens_plugin.formats.instances import read_labelled_cloud
from ipens_plugin.formats.traits_csv import write_traits_csv
from ipens_plugin.geometry.units import units_per_cm
from ipens_plugin.runtime import ieee_floats
from ipens_plugin.traits.leaf_surface import MESH_NOISE_VOXELS, leaf_surface, smooth_sheet
from ipens_plugin.traits.length import Centerline, centerline, main_branch, paper_walk_length
from ipens_plugin.traits.meshing import loop_subdivide, mesh_area
from ipens_plugin.traits.preprocess import (config_for, finite_points, mean_spacing, preprocess,
                                            project_to_local_quadrics)
from ipens_plugin.traits.shape import (SHAPE_PRIOR_SD, EllipsoidFit, fit_ellipsoid_noisy, fit_plant_grains,
                                       fit_shared_noise)
from ipens_plugin.traits.volume import TraitError, alpha_solid, convex_hull_volume, volume_voxels


_RULES = {"grain": "grain", "grains": "grain", "seed": "grain",
          "panicle": "panicle", "panicles": "panicle", "spike": "panicle", "ear": "panicle",
          "leaf": "leaf", "leaves": "leaf", "blade": "leaf",
          "stem": "stem", "stems": "stem", "culm": "stem", "tiller": "stem"}

MIN_POINTS = {"grain": 20, "panicle": 20, "leaf": 30, "stem": 15, "other": 20}
SOLID_MLS_NEIGHBOURS = 40
"""Panicle points are moved onto the quadric fitted to their 40 nearest neighbours (a ~3 mm patch at the 0.5 mm
voxel) before the alpha solid: the scatter across the surface would otherwise inflate the solid."""
ELLIPSOID_MAX_MISFIT = 0.2
"""A grain's `volume` is the noise-aware ellipsoid fit when its six moments agree with the fitted model within 20 % RMS
or within what as many points drawn from that ellipsoid reach by chance (`EllipsoidFit.is_ellipsoid`), else the alpha
solid. Measured at the maximum-likelihood fit: generated grains of ~150 points with 1 mm noise read up to 0.20 (one of
30 on the bench's seed 0, whose alpha solid then read 5.4x its volume), where chance reaches 0.25-0.5; a clean 7 x 3 x
2 mm box of 2000 points reads 0.19 against a chance 0.07 (alpha solid), of 180 points 0.15-0.20 against 0.15-0.24
(ellipsoid, +3 to +12 %, where the alpha solid reads -5 to -8 %); two clean touching grains 0.17 against 0.13 (an
ellipsoid to either bound). Under noise the fit takes much of a misfit as noise, so the gate only catches clearly
non-ellipsoidal, well-sampled clouds."""
FLAT_GRAIN_SHARE = 0.1
"""A grain whose fitted ellipsoid is thinner than this share of the noise sigma shows no thickness the noise leaves
room for: its volume is near 0 and says nothing, and the note says so. Radiance-field grains do this where the
plant's sigma is held: the README demo's exported grains are flat blobs whose thinnest scatter (1.1-1.3 mm) the
plant's 1.4 mm explains, and all 9 of its measured grains fitted a thinnest semi-axis under 0.0005 mm. Of 60 of
`bench_traits.py`'s noisy grains, each fitted alone with sigma held at the true 1 mm, one did."""


@dataclass(frozen=True)
class PlantNoise:
    """The reconstruction's noise level, measured once per plant on organs with many points."""

    sigma: float
    """Noise standard deviation per coordinate (dataset units)."""
    source: str
    """Where it came from, for the row's note."""


SHARED_NOISE_MAX_SE = 0.03
"""The grains' joint noise is taken over the leaves' where its standard error (in log sigma) is at most 3 %: between the
two regimes measured on `bench_traits.py`'s noisy grains. Plants of 7-8 grains (SE 3.3-4.5 %, seeds 0-4): the joint
sigma and the leaves' gave the same median volume error on average (22 % / 23 %, the joint one more variable: 18-35 %).
One plant of 30 grains (SE 1.9-2.0 %): the joint one read 19 / 16 / 17 % against the leaves' 32 / 18 / 19 % (seeds
0-2). At 40 grains (the most `shape.fit_shared_noise` takes) the SE is about 1.6 %."""


def plant_noise(rows: List[Dict[str, object]], grain_clouds: List[np.ndarray]) -> Optional[PlantNoise]:
    """The noise sigma the grains' ellipsoids hold fixed: the grains' joint one, or the median of the leaves'.

    A grain of ~150 points jittered by its half-thickness cannot tell noise from thickness: with sigma fitted to its
    own points the Cramer-Rao bound on its log volume is a 42 % standard deviation, 22 % with sigma known
    (shape.fit_ellipsoid_noisy), and the volume follows sigma about 4x. Where the plant has enough noisy grains their
    joint sigma (`shape.fit_shared_noise`) is their own noise, and it is taken when its standard error is at most
    SHARED_NOISE_MAX_SE or no leaf gave a sigma. Otherwise the leaves': a leaf has thousands of points on a surface
    that is locally a quadric, so its `noise_sigma` is good to a per cent or two (the bench's plants 0.3-2 % high),
    and the median over leaves keeps one wavy or mislabelled leaf from setting it; the noise is then taken to be the
    same on every organ of one reconstruction. None: each grain fits its own.
    """
    shared = fit_shared_noise(grain_clouds, ELLIPSOID_MAX_MISFIT)
    sigmas = [float(r["noise_sigma"]) for r in rows
              if organ_rule(str(r.get("label"))) == "leaf" and r.get("noise_sigma") is not None
              and np.isfinite(float(r["noise_sigma"]))]
    if shared is not None and (shared.log_se <= SHARED_NOISE_MAX_SE or not sigmas):
        return PlantNoise(shared.sigma, f"joint fit of {shared.n_grains} grains: {shared.sigma:.3g}, "
                                        f"standard error {shared.log_se:.1%}")
    if not sigmas:
        return None
    sigma = float(np.median(sigmas))
    return PlantNoise(sigma, f"median of {len(sigmas)} lea{'f' if len(sigmas) == 1 else 'ves'}: {sigma:.3g}")


def organ_rule(label: str) -> str:
    """'grain' | 'panicle' | 'leaf' | 'stem' | 'other' for a target label."""
    return _RULES.get(str(label).strip().lower(), "other")


@dataclass
class _Row:
    values: Dict[str, object]
    notes: List[str]

    def attempt(self, what: str, fn: Callable[[], Dict[str, object]]) -> None:
        """Run one trait computation; a TraitError leaves its figures empty and adds a note. Strings pass as they are."""
        try:
            figures = fn()
            for key, value in figures.items():
                if not isinstance(value, str) and (value is None or not np.isfinite(value)):
                    raise TraitError(f"{key} is not finite")
            self.values.update({k: v if isinstance(v, str) else float(v) for k, v in figures.items()})
        except TraitError as err:
            self.notes.append(f"{what}: {err}")
        except (ValueError, np.linalg.LinAlgError, RuntimeError, MemoryError) as err:
            self.notes.append(f"{what}: failed ({type(err).__name__}: {str(err).splitlines()[0] if str(err) else ''})")


def _solid(points: np.ndarray, spacing: float, voxel: float, keep: Dict[str, object], rule: str,
           dense: np.ndarray, plant_noise: Optional[PlantNoise], grain_fit: Optional[EllipsoidFit] = None
           ) -> Dict[str, float]:
    solid = alpha_solid(points, spacing)
    keep["solid"] = solid
    if solid.note:
        keep["note"] = solid.note
    out = {"volume": solid.volume, "volume_alpha": solid.volume, "volume_hull": convex_hull_volume(points),
           "alpha": solid.alpha, "volume_voxels": volume_voxels(len(points), voxel)}
    if rule == "panicle" and len(points) > SOLID_MLS_NEIGHBOURS:
        smooth = project_to_local_quadrics(points, SOLID_MLS_NEIGHBOURS)
        out["volume"] = alpha_solid(smooth, mean_spacing(smooth)).volume
    elif rule == "grain":
        notes = [keep["note"]] if "note" in keep else []
        try:
            fit = grain_fit or fit_ellipsoid_noisy(dense, plant_noise.sigma if plant_noise else None)
        except TraitError as err:
            notes.append(str(err))
        else:
            out["volume_ellipsoid"], out["noise_sigma"] = fit.volume, fit.sigma
            if fit.sigma_given:
                notes.append(f"ellipsoid noise sigma = the plant's ({plant_noise.source})")
                if fit.pooled_with:
                    notes.append(f"axis ratios drawn to the mean of the plant's {fit.pooled_with} grains "
                                 f"(prior SD {SHAPE_PRIOR_SD:.0%})")
            elif plant_noise:
                notes.append(f"ellipsoid noise sigma fitted to the grain (the plant's {plant_noise.sigma:.3g}, "
                             f"{plant_noise.source}, is below the fit's resolution)")
            else:
                notes.append("ellipsoid noise sigma fitted to the grain "
                             "(no leaf, nor enough noisy grains, gave the plant's)")
            thinnest = float(np.min(fit.semi_axes))
            if thinnest < FLAT_GRAIN_SHARE * fit.sigma:
                notes.append(f"ellipsoid flat: thinnest semi-axis {thinnest:.2g} under noise sigma {fit.sigma:.3g}, "
                             "the points show no thickness (volume unreliable)")
            if fit.is_ellipsoid(ELLIPSOID_MAX_MISFIT):
                out["volume"] = fit.volume
            else:
                notes.append(f"ellipsoid misfit {fit.residual:.2f} (chance reaches {fit.chance_misfit:.2f}); "
                             "volume = alpha solid")
        if notes:
            keep["note"] = "; ".join(notes)
    return out


def _solid_area(points: np.ndarray, keep: Dict[str, object]) -> Dict[str, float]:
    solid = keep.get("solid")
    if solid is None or len(solid.faces) == 0:
        raise TraitError("no closed surface")
    area_hull = mesh_area(points, solid.faces)
    sub_v, sub_f = loop_subdivide(points, solid.faces, 1)
    # the boundary of a union of tetrahedra is closed: nothing to fill
    return {"area_hull": area_hull, "area_repaired": area_hull, "area": mesh_area(sub_v, sub_f)}


def _midrib(points: np.ndarray, spacing: float, row: _Row) -> Optional[Centerline]:
    """The leaf's midrib (its `length`), or None with a note: the surface methods then do without it."""
    try:
        line = centerline(points, spacing)
    except TraitError as err:
        row.notes.append(f"length: {err}")
        return None
    row.values["length"] = float(line.length)
    return line


CURL_REFINE_VOXELS = 2.5
"""A leaf whose midrib chart reads its sections curled tighter than 2.5 voxel edges (the median arc radius) is
measured again at a finer voxel: a rolled wheat blade of 1-1.5 mm radius at the 0.8 mm leaf voxel keeps a handful
of vertices around its roll, the mesh cuts across it, and the blade read 10-45 % narrow. The chart reads a roll's
radius about 25 % short at the default voxel (rice blades of 1.8-2.4 mm read 1.3-1.8 mm)."""
CURL_VOXELS_PER_RADIUS = 3.0
"""The finer voxel edge is a third of the read arc radius (generated rolled wheat blades: 0.4 mm left them 2-21 %
narrow, 0.3 mm 0.4-3 %, except one of 1.0 mm radius, -29 %)."""
CURL_MAX_POINTS = 20000
"""The finer voxel keeps at most about this many points (a dense scan of a large curled leaf stays tractable)."""


def _curl_voxel(curl_radius: float, voxel: float, sigma: float, n_used: int, n_raw: int) -> Optional[float]:
    """The finer voxel edge (dataset units) at which a tightly curled leaf is measured again, or None.

    None where the leaf does not curl tighter than CURL_REFINE_VOXELS edges, where it already keeps nearly every
    point, or where the noise sets the mesh's edge (`smooth_sheet`'s floor of MESH_NOISE_VOXELS sigma).
    """
    if not curl_radius < CURL_REFINE_VOXELS * voxel or n_used >= 0.8 * n_raw:
        return None
    finer = max(curl_radius / CURL_VOXELS_PER_RADIUS, MESH_NOISE_VOXELS * sigma,
                voxel * np.sqrt(n_used / CURL_MAX_POINTS))
    return float(finer) if finer < 0.8 * voxel else None


def _leaf(points: np.ndarray, line: Optional[Centerline], spacing: float, voxel: float, dense: np.ndarray,
          sigma: float, notes: List[str], keep: Dict[str, object]) -> Dict[str, object]:
    out, note = leaf_surface(points, line, spacing, voxel, dense, sigma)
    keep["curl_radius"] = out.pop("curl_radius", np.inf)
    if note:
        notes.append(f"leaf surface: {note}")
    return out


def _length(points: np.ndarray, spacing: float) -> Dict[str, float]:
    return {"length": centerline(main_branch(points), spacing).length}


def _walk(points: np.ndarray) -> Dict[str, float]:
    return {"length_walk": paper_walk_length(points)[0]}


@ieee_floats()
def compute_traits(points: np.ndarray, label: str, units: str, instance_id: int = 0,
                   voxel_cm: Optional[float] = None, plant_noise: Optional[PlantNoise] = None,
                   grain_fit: Optional[EllipsoidFit] = None) -> Dict[str, object]:
    """One trait-table row (dict keyed by COLUMNS; missing figures are absent) for one organ's points [N, 3].

    plant_noise: the reconstruction's noise measured on the plant's grains or leaves (`plant_noise`); a grain's
    ellipsoid holds it fixed instead of fitting it to its own few points. None: the grain fits its own.
    grain_fit: a grain's ellipsoid fitted with its plant's grains (`shape.fit_plant_grains`, on these points' finite
    ones); None: fitted here.
    """
    rule = organ_rule(label)
    row = _Row(values={"id": int(instance_id), "label": str(label), "units": str(units)}, notes=[])
    raw, n_bad = finite_points(points)
    row.values["n_points"] = int(len(np.asarray(points).reshape(-1, 3)))
    if n_bad:
        row.notes.append(f"dropped {n_bad} non-finite points")
    config, unit_note = config_for(rule, units, voxel_cm)
    if unit_note:
        row.notes.append(unit_note)
    row.values["voxel_size"] = config.voxel_size
    pts = preprocess(raw, config) if len(raw) else raw
    if len(pts) < MIN_POINTS[rule] <= len(raw) and config.voxel_size > 0:
        # an organ a few voxels across (a tomato leaflet at the rice-leaf voxel): keep every point instead
        row.notes.append(f"voxel edge {config.voxel_size:.3g} leaves {len(pts)} points: kept every point")
        config = replace(config, voxel_size=0.0)
        row.values["voxel_size"] = 0.0
        pts = preprocess(raw, config)
    sigma = 0.0
    if rule == "leaf" and len(pts) >= MIN_POINTS[rule]:
        pts, sigma, edge = smooth_sheet(pts, raw, config.voxel_size)
        config = replace(config, voxel_size=edge)
        row.values["voxel_size"] = edge
    row.values["n_points_used"] = int(len(pts))
    if len(pts) < MIN_POINTS[rule]:
        row.notes.append(f"too few points after pre-processing ({len(pts)} < {MIN_POINTS[rule]})")
        row.values["note"] = "; ".join(row.notes)
        return row.values
    spacing = mean_spacing(pts)
    keep: Dict[str, object] = {}
    if spacing <= 0:
        row.notes.append("degenerate shape (coincident points)")
    elif rule in ("grain", "panicle"):
        row.attempt("volume", lambda: _solid(pts, spacing, config.voxel_size, keep, rule, raw, plant_noise, grain_fit))
        row.attempt("area", lambda: _solid_area(pts, keep))
    elif rule == "leaf":
        line = _midrib(pts, spacing, row)
        row.attempt("length_walk", lambda: _walk(pts))
        row.attempt("leaf surface", lambda: _leaf(pts, line, spacing, config.voxel_size, raw, sigma, row.notes, keep))
        finer = None if voxel_cm is not None else _curl_voxel(
            float(keep.get("curl_radius", np.inf)), config.voxel_size, sigma, len(pts), len(raw))
        if finer is not None:
            refined = compute_traits(points, label, units, instance_id, finer / units_per_cm(units)[0], plant_noise)
            if all(refined.get(t) is not None for t in ("area", "width")):
                refined["note"] = "; ".join(
                    [f"leaf curls tighter than its voxel edge {config.voxel_size:.3g} (arc radius "
                     f"{float(keep['curl_radius']):.3g}): measured again at {finer:.3g}"]
                    + ([str(refined["note"])] if "note" in refined else []))
                return refined
    elif rule == "stem":
        row.attempt("length", lambda: _length(pts, spacing))
        row.attempt("length_walk", lambda: _walk(pts))
    else:
        row.attempt("volume", lambda: _solid(pts, spacing, config.voxel_size, keep, rule, raw, None))
        row.attempt("area", lambda: _solid_area(pts, keep))
        row.attempt("length", lambda: _length(pts, spacing))
    if "note" in keep:
        row.notes.append(f"volume: {keep['note']}")
    if rule in ("grain", "panicle", "other") and "volume_voxels" not in row.values:
        row.values["volume_voxels"] = volume_voxels(len(pts), config.voxel_size)
    if row.notes:
        row.values["note"] = "; ".join(row.notes)
    return row.values


BLAS_THREADS = 1
"""The trait math is many small matrix products and factorisations per organ, where a second BLAS thread only waits
for the first: the bench's plant (40 grains, 6 leaves, 3 stems) took 20.4-27.8 s of CPU and 11.7-16.3 s wall with
OpenBLAS's 2 threads, 10.8-11.8 s of both with 1 (AMD EPYC, 2 cores, alternating in one process). The cores are
used by measuring organs side by side instead (`organ_threads`)."""


def organ_threads() -> int:
    """Organs measured side by side: OMP_NUM_THREADS where set (a trial's plant job sets it to its cores), else the
    cores this process may run on. Threads, not processes: NumPy and SciPy release the GIL in the array work, and a
    trial's worker processes may not start processes of their own."""
    given = os.environ.get("OMP_NUM_THREADS", "")
    return max(1, int(given)) if given.isdigit() else max(1, len(os.sched_getaffinity(0)))


@ieee_floats()
def traits_rows(points: np.ndarray, instance: np.ndarray, labels_by_id: Dict[int, str], units: str,
                voxel_cm: Optional[float] = None, progress: bool = True,
                notes_by_id: Optional[Dict[int, str]] = None) -> List[Dict[str, object]]:
    """One row per target id (those in labels_by_id and those present in `instance`, 0 excluded), in id order.

    The leaves are measured first; the plant's noise (`plant_noise`: the grains' joint one, or the median of the
    leaves') goes to the grains' ellipsoid fits, which are made together (`shape.fit_plant_grains`: their axis
    ratios drawn to the plant's mean shape). Organs, and the grains' fits, run on `organ_threads` threads; the rows do
    not depend on how many.

    notes_by_id: the instances file's own note per target (e.g. "no points: ..."), put first in the row's note.
    """
    ids = sorted(set(int(i) for i in labels_by_id) | set(int(i) for i in np.unique(instance) if i > 0))
    label = {tid: labels_by_id.get(tid, "unknown") for tid in ids}
    leaves = [tid for tid in ids if organ_rule(label[tid]) == "leaf"]
    others = [tid for tid in ids if organ_rule(label[tid]) != "leaf"]
    organ = {tid: points[instance == tid] for tid in ids}  # the grains' are read twice: noise, then rows
    rows: Dict[int, Dict[str, object]] = {}
    # the pool's threads start inside ieee_floats and keep its mode (a new thread takes its creator's floating-point
    # environment; one made outside would flush denormals where the trainer is imported, and cKDTree needs them)
    with threadpool_limits(limits=BLAS_THREADS), ThreadPoolExecutor(organ_threads()) as pool, \
            tqdm(total=len(ids), desc="ipens-traits", unit="instance", disable=not progress, file=sys.stderr) as bar:

        def measure(tids: List[int], noise: Optional[PlantNoise], grain_fits: Dict[int, Optional[EllipsoidFit]]) -> None:
            def one(tid: int) -> Dict[str, object]:
                return compute_traits(organ[tid], label[tid], units, tid, voxel_cm, noise, grain_fits.get(tid))

            for tid, row in zip(tids, pool.map(one, tids)):
                rows[tid] = row
                bar.update()

        # leaves first: theirs is the plant's noise where its grains do not fix one
        measure(leaves, None, {})
        grain_ids = [g for g in others if organ_rule(label[g]) == "grain"]
        grains = [finite_points(organ[g])[0] for g in grain_ids]
        noise = plant_noise(list(rows.values()), grains) if others else None
        grain_fits = dict(zip(grain_ids, fit_plant_grains(grains, noise.sigma if noise else None, ELLIPSOID_MAX_MISFIT,
                                                          map_fn=pool.map)))
        measure(others, noise, grain_fits)
    for tid, given in (notes_by_id or {}).items():
        if given and tid in rows:
            rows[tid]["note"] = "; ".join(n for n in (given, rows[tid].get("note")) if n)
    return [rows[tid] for tid in ids]


def write_trait_table(instances: Path, output: Path, units: Optional[str] = None, voxel_cm: Optional[float] = None,
                      overwrite: bool = False, progress: bool = True) -> List[Dict[str, object]]:
    """The trait table of a labelled cloud, written to `output` (docs/formats.md §5); returns its rows.

    The one traits path: `ipens-traits`, `ns-export ipens-traits` and the viewer's Export button call it.
    `units` overrides the cloud's; an existing `output` is refused unless `overwrite`.
    """
    if Path(output).exists() and not overwrite:
        raise FileExistsError(f"{output} exists; pass --overwrite to replace it")
    cloud = read_labelled_cloud(instances)
    rows = traits_rows(cloud.points, cloud.instance, cloud.labels_by_id, units or cloud.units, voxel_cm, progress,
                       cloud.notes_by_id)
    if not rows:
        raise ValueError(f"{instances}: no instances (every point has instance 0)")
    write_traits_csv(output, rows)
    return rows


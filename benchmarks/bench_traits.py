"""Trait extraction on generated organs with analytic truth (issue 5 targets).

Organs come from `ipens_plugin.synth.organs` (rice and wheat leaves, rice grains, wheat spikes,
stems), sampled area-uniformly at DENSITY points per cm^2. Prints, for each trait, the median
absolute relative error and R^2 against truth, clean and with realistic noise (isotropic Gaussian
jitter of sigma = 1 mm on every coordinate, and 20 % of the points dropped on one side: 40 % of
the points on one half, split by a random horizontal plane through the centroid), over `--draws` independent draws
of the organs and their samples (3 by default, pooled; each draw's median beside the targeted traits: a median over
38 grains and spikes read 12 % with `--seed 0` and 19 % with `--seed 3`), then the time
for one plant of 40 grains, 6 leaves and 3 stems. Every figure comes from `traits_rows` on a labelled cloud of a
whole plant (`--plants`, 4 by default), as `ipens-traits` computes it, so the grains take their plant's noise: the
leaves' with 7-8 grains a plant, the grains' joint one with `--plants 1` (30 grains, as on one panicle).

Then realistic leaves (issue 17), one degradation per case on `--n-realistic` leaves each: cross-sections
curled into a U (180 deg) or rolled (300 deg, with 180 deg of extra twist), folded at the midrib (a 120 deg
V), one-sided sampling (one half of the blade at a quarter of the density), holes of 10-30 % of the
surface (discs of 0.6 x the width, centred within 0.2 x the width of the midrib), density varying 5x along the blade, 2 mm noise, and 5 % outliers from the neighbouring stem.
Truth: the leaf's midrib length, its flat (developed) width and the one-sided area of the deformed mesh.

    .venv/bin/python benchmarks/bench_traits.py [--n-leaves 32] [--n-grains 30] [--n-spikes 8] [--n-realistic 12]
"""

from __future__ import annotations

import argparse
import time
from typing import Dict, List, Tuple

import numpy as np
from scipy.spatial import cKDTree

from ipens_plugin.evaluation.metrics import trait_errors
from ipens_plugin.synth import organs as og
from ipens_plugin.traits.table import traits_rows

DENSITY = 400.0
"""Surface samples per cm^2 (about 0.5 mm apart)."""
JITTER_CM = 0.1
DROP_FRACTION = 0.2
N_PLANTS = 4
"""The organs are dealt round-robin to this many plants by default (8 leaves, 7 or 8 grains, 2 spikes, 1 or 2 stems each
at the defaults), each measured as one labelled cloud by `traits_rows`: the grains take their plant's noise."""

TARGETS = {  # trait: (max median |rel err|, min R^2)
    "leaf length": (0.03, 0.95), "leaf width": (0.08, 0.95), "leaf area": (0.08, 0.95),
    "volume": (0.15, 0.90),
}


TRAITS = {  # organ label: (printed name, trait-table column, truth key)
    "leaf": [("leaf length", "length", "length"), ("leaf width", "width", "width"), ("leaf area", "area", "area"),
             ("leaf length_walk (paper)", "length_walk", "length"), ("leaf area_hull (paper)", "area_hull", "area"),
             ("leaf area_subdivided (paper)", "area_subdivided", "area"),
             ("leaf width_max_raw (paper)", "width_max_raw", "width")],
    "stem": [("stem length", "length", "length"), ("stem length_walk (paper)", "length_walk", "length")],
    "grain": [("volume", "volume", "volume"), ("volume_voxels (paper)", "volume_voxels", "volume"),
              ("grain volume", "volume", "volume"), ("grain volume_voxels (paper)", "volume_voxels", "volume")],
    "panicle": [("volume", "volume", "volume"), ("volume_voxels (paper)", "volume_voxels", "volume"),
                ("spike volume", "volume", "volume"), ("spike volume_voxels (paper)", "volume_voxels", "volume")],
}


def sample(organ: og.OrganMesh, rng: np.random.Generator) -> np.ndarray:
    n = int(round(og.mesh_area(organ.vertices, organ.faces) * DENSITY))
    pts, _, _ = og.sample_surface([organ.vertices], [organ.faces], [1], rng, n_points=n, min_points=60)
    return pts


def degrade(points: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """1 mm jitter and 20 % of the points dropped on one side."""
    noisy = points + rng.normal(scale=JITTER_CM, size=points.shape)
    a = rng.uniform(0, 2 * np.pi)
    side = (noisy - noisy.mean(axis=0)) @ np.array([np.cos(a), np.sin(a), 0.0]) > 0
    drop = side & (rng.random(len(noisy)) < DROP_FRACTION / max(side.mean(), 1e-9))
    return noisy[~drop]


def build_organs(args: argparse.Namespace, rng: np.random.Generator) -> List[og.OrganMesh]:
    organs = [og.make_leaf(rng, "rice" if i % 2 == 0 else "wheat") for i in range(args.n_leaves)]
    organs += [og.make_grain(rng, axis=rng.normal(size=3)) for _ in range(args.n_grains)]
    organs += [og.make_spike(rng, direction=rng.normal(size=3) * [0.3, 0.3, 1.0]) for _ in range(args.n_spikes)]
    organs += [og.make_stem(rng, "rice" if i % 2 == 0 else "wheat") for i in range(args.n_stems)]
    return organs


def table(clouds: List[np.ndarray], labels: List[str]) -> List[Dict[str, object]]:
    """The trait rows of one plant made of `clouds` (one organ each, cm), by the `ipens-traits` path.

    Row k is cloud k's."""
    points = np.concatenate(clouds)
    instance = np.repeat(np.arange(1, len(clouds) + 1), [len(c) for c in clouds])
    return traits_rows(points, instance, {k + 1: lab for k, lab in enumerate(labels)}, "cm", progress=False)


def run(organs: List[og.OrganMesh], rng: np.random.Generator, noisy: bool,
        n_plants: int = N_PLANTS) -> Dict[str, Tuple[list, list]]:
    clouds = []
    for organ in organs:
        pts = sample(organ, rng)
        clouds.append(degrade(pts, rng) if noisy else pts)
    rows: Dict[int, Dict[str, object]] = {}
    for plant in range(n_plants):
        members = list(range(plant, len(organs), n_plants))
        rows.update(zip(members, table([clouds[k] for k in members], [organs[k].label for k in members])))
    pairs: Dict[str, Tuple[list, list]] = {}
    for k, organ in enumerate(organs):
        row = rows[k]
        for name, key, truth_key in TRAITS[organ.label]:
            pred, true = pairs.setdefault(name, ([], []))
            value = row.get(key)
            pred.append(float(value) if value is not None else np.nan)
            true.append(organ.traits[truth_key])
    return pairs


def draw_rng(seed: int, draw: int, stream: int) -> np.random.Generator:
    """Stream `stream` of draw `draw`: draw 0 keeps the bench's single-draw seeds (seed + stream), so its figures
    are those of earlier runs; later draws take independent streams."""
    return np.random.default_rng(seed + stream if draw == 0 else [seed, draw, stream])


def report(draws: List[Dict[str, Tuple[list, list]]], label: str) -> Dict[str, Dict[str, float]]:
    """Median |relative error|, R^2 and RMSE per trait over the pooled draws; each draw's median beside the
    targeted ones (a median over 38 grains and spikes moves by points from one draw of the organs to the next)."""
    print(f"\n{label}")
    print(f"  {'trait':30s} {'n':>3s} {'med|rel|':>9s} {'R2':>7s} {'RMSE':>8s} {'missing':>7s}  target")
    out = {}
    for name in draws[0]:
        pred_a = np.concatenate([d[name][0] for d in draws]).astype(np.float64)
        true_a = np.concatenate([d[name][1] for d in draws]).astype(np.float64)
        ok = np.isfinite(pred_a)
        err = trait_errors(pred_a, true_a)
        med = err["median_rel"]
        out[name] = {"median": med, "r2": err["r2"]}
        target = TARGETS.get(name)
        verdict = ""
        if target:
            hit = med <= target[0] and err["r2"] >= target[1] and ok.all()
            verdict = f"<= {target[0]:.0%}, R2 >= {target[1]}: {'met' if hit else 'MISSED'}"
            if len(draws) > 1:
                verdict += "; each draw " + " / ".join(f"{trait_errors(*d[name])['median_rel']:.2%}" for d in draws)
        print(f"  {name:30s} {len(pred_a):3d} {med:9.2%} {err['r2']:7.3f} {err['rmse']:8.4f} {int((~ok).sum()):7d}  {verdict}")
    return out


ACROSS_SAMPLES = 21
"""Vertices across a realistic leaf's blade (a curled cross-section needs more than the synth leaf's 5)."""
REALISTIC_CASES = ("U-shaped cross-section", "rolled + twisted", "folded (V)", "one-sided sampling",
                   "holes 10-30 %", "density 5x along", "2 mm noise", "5 % stem outliers")
REALISTIC_TARGET = 0.05
"""Median |relative error| of area, length and width on every case, and no leaf without values."""


def shaped_leaf(rng: np.random.Generator, species: str, case: str) -> Tuple[og.OrganMesh, np.ndarray]:
    """A synth leaf rebuilt with a curled, rolled or folded cross-section: (organ, [V] across parameter u in [-1, 1]).

    Each cross-section keeps its arc length (the flat width), so `width` and `length` stay the synth leaf's and
    `area` is the deformed mesh's.
    """
    base = og.make_leaf(rng, species)
    rows = base.vertices.reshape(-1, 5, 3)
    mid = rows[:, 2]
    across = rows[:, 4] - rows[:, 0]
    half = 0.5 * np.linalg.norm(across, axis=1)
    across = across / np.maximum(2.0 * half, 1e-12)[:, None]
    tangent = np.gradient(mid, axis=0)
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    t = np.linspace(0.0, 1.0, len(mid))
    if case == "rolled + twisted":  # extra twist of the blade about its midrib
        tau = np.pi * t
        across = np.cos(tau)[:, None] * across + np.sin(tau)[:, None] * np.cross(tangent, across)
    normal = np.cross(tangent, across)
    u = np.linspace(-1.0, 1.0, ACROSS_SAMPLES)
    if case in ("U-shaped cross-section", "rolled + twisted"):
        theta = np.radians(180.0 if case.startswith("U") else 300.0)
        a = 0.5 * theta * u  # half the arc per unit u; the arc of u in [-1, 1] is 2 * half long
        x, y = np.sin(a) / (0.5 * theta), (1.0 - np.cos(a)) / (0.5 * theta)
    elif case == "folded (V)":
        phi = np.radians(30.0)  # each half rises 30 deg: a 120 deg V
        x, y = u * np.cos(phi), np.abs(u) * np.sin(phi)
    else:
        x, y = u, np.zeros_like(u)
    verts = (mid[:, None] + half[:, None, None] * (x[None, :, None] * across[:, None] + y[None, :, None] * normal[:, None]))
    n_rows, nu = len(mid), ACROSS_SAMPLES
    i = np.arange(n_rows - 1)[:, None] * nu
    j = np.arange(nu - 1)[None, :]
    a_, b_, c_, d_ = i + j, i + j + 1, i + nu + j, i + nu + j + 1
    faces = np.concatenate([np.stack([a_, b_, d_], -1).reshape(-1, 3), np.stack([a_, d_, c_], -1).reshape(-1, 3)])
    verts = verts.reshape(-1, 3)
    traits = dict(base.traits, area=og.mesh_area(verts, faces))
    return og.OrganMesh("leaf", verts, faces.astype(np.int64), traits, axis=base.axis), np.tile(u, n_rows)


def realistic_sample(organ: og.OrganMesh, u: np.ndarray, case: str, rng: np.random.Generator) -> np.ndarray:
    """Surface samples of `organ` with the case's sampling defect (see the module docstring)."""
    n = int(round(og.mesh_area(organ.vertices, organ.faces) * DENSITY))
    pts, _, src = og.sample_surface([organ.vertices], [organ.faces], [1], rng, n_points=n, min_points=60)
    face_u = u[organ.faces].mean(axis=1)[src[:, 1]]
    s = np.linalg.norm(np.diff(organ.axis, axis=0), axis=1)
    _, foot = cKDTree(organ.axis).query(pts)
    t = (np.concatenate([[0.0], np.cumsum(s)]) / s.sum())[foot]
    if case == "one-sided sampling":
        pts = pts[(face_u > 0) | (rng.random(len(pts)) < 0.25)]
    elif case == "holes 10-30 %":
        goal = rng.uniform(0.1, 0.3)
        keep = np.ones(len(pts), dtype=bool)
        inner = np.flatnonzero(np.abs(face_u) < 0.4)
        while (~keep).mean() < goal:  # discs inside the blade (a hole, not a notch) until the goal is reached
            centre = pts[rng.choice(inner)]
            keep &= np.linalg.norm(pts - centre, axis=1) > 0.3 * organ.traits["width"]
        pts = pts[keep]
    elif case == "density 5x along":
        pts = pts[rng.random(len(pts)) < (0.2 + 0.8 * t if rng.random() < 0.5 else 1.0 - 0.8 * t)]
    elif case == "2 mm noise":
        pts = pts + rng.normal(scale=0.2, size=pts.shape)
    elif case == "5 % stem outliers":
        stem = og.make_stem(rng, "rice", base=organ.axis[0] - [0.0, 0.0, 5.0], length=15.0)
        near, _ = og.sample_surface([stem.vertices], [stem.faces], [2], rng, n_points=20000)[:2]
        d, _ = cKDTree(pts).query(near)
        pts = np.concatenate([pts, near[np.argsort(d)[:int(0.05 * len(pts))]]])
    return pts


def realistic(args: argparse.Namespace, rng: np.random.Generator) -> bool:
    print(f"\nrealistic leaves ({args.n_realistic} per case, {DENSITY:.0f} pts/cm^2): median |rel err| "
          f"(max), leaves without values; target <= {REALISTIC_TARGET:.0%} and none missing")
    print(f"  {'case':24s} {'area':>16s} {'length':>16s} {'width':>16s} {'missing':>7s}  methods")
    all_met = True
    for case in args.cases:
        errors = {t: [] for t in ("area", "length", "width")}
        missing, methods = 0, set()
        for k in range(args.n_realistic):
            organ, u = shaped_leaf(rng, "rice" if k % 2 == 0 else "wheat", case)
            row = table([realistic_sample(organ, u, case, rng)], ["leaf"])[0]
            missing += any(row.get(t) is None for t in errors)
            methods.add(str(row.get("method")))
            for t in errors:
                if row.get(t) is not None:
                    errors[t].append(abs(float(row[t]) / organ.traits[t] - 1.0))
        meds = {t: float(np.median(e)) if e else np.nan for t, e in errors.items()}
        met = missing == 0 and all(m <= REALISTIC_TARGET for m in meds.values())
        all_met &= met
        print(f"  {case:24s} " + " ".join(f"{meds[t]:7.1%} ({max(errors[t], default=np.nan):5.0%})" for t in errors)
              + f" {missing:7d}  {','.join(sorted(methods))}  {'met' if met else 'MISSED'}")
    return all_met


def plant_time(rng: np.random.Generator) -> Tuple[float, float]:
    """(wall, CPU) seconds of the trait rows of one plant; CPU time is what an unloaded machine would take."""
    organs = ([og.make_grain(rng, axis=rng.normal(size=3)) for _ in range(40)]
              + [og.make_leaf(rng, "rice") for _ in range(6)] + [og.make_stem(rng, "rice") for _ in range(3)])
    clouds, labels = [sample(o, rng) for o in organs], [o.label for o in organs]
    table(clouds[:1], labels[:1])  # imports (Open3D) outside the timing
    start, start_cpu = time.perf_counter(), time.process_time()
    table(clouds, labels)
    return time.perf_counter() - start, time.process_time() - start_cpu


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n-leaves", type=int, default=32)
    parser.add_argument("--n-grains", type=int, default=30)
    parser.add_argument("--n-spikes", type=int, default=8)
    parser.add_argument("--n-stems", type=int, default=6)
    parser.add_argument("--n-realistic", type=int, default=12, help="leaves per realistic case")
    parser.add_argument("--only-realistic", action="store_true", help="skip the clean and noisy passes")
    parser.add_argument("--cases", nargs="+", default=list(REALISTIC_CASES), choices=REALISTIC_CASES)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--plants", type=int, default=N_PLANTS, help="plants the organs are dealt to")
    parser.add_argument("--draws", type=int, default=3,
                        help="independent draws of the organs and their samples in the clean and noisy passes, pooled")
    args = parser.parse_args()
    if args.draws < 1:
        parser.error(f"--draws must be at least 1 (got {args.draws})")
    if args.only_realistic:
        realistic(args, np.random.default_rng(args.seed + 4))
        return
    t0 = time.perf_counter()
    passes: Dict[str, List[Dict[str, Tuple[list, list]]]] = {"clean": [], "noisy": []}
    for draw in range(args.draws):
        organs = build_organs(args, draw_rng(args.seed, draw, 0))
        passes["clean"].append(run(organs, draw_rng(args.seed, draw, 1), noisy=False, n_plants=args.plants))
        passes["noisy"].append(run(organs, draw_rng(args.seed, draw, 2), noisy=True, n_plants=args.plants))
    pooled = f"{args.draws} draw(s) of the organs pooled"
    clean = report(passes["clean"], f"clean surface samples ({DENSITY:.0f} pts/cm^2), {args.plants} plants, {pooled}")
    noisy = report(passes["noisy"], f"noisy: {JITTER_CM * 10:.0f} mm jitter, {DROP_FRACTION:.0%} dropped on one side, "
                   f"{args.plants} plants, {pooled}")
    print(f"\n  (the passes took {time.perf_counter() - t0:.1f} s)")
    print("\ndegradation (noisy - clean)")
    for name in clean:
        if name in noisy:
            print(f"  {name:30s} median {clean[name]['median']:7.2%} -> {noisy[name]['median']:7.2%}   "
                  f"R2 {clean[name]['r2']:.3f} -> {noisy[name]['r2']:.3f}")
    realistic(args, np.random.default_rng(args.seed + 4))
    seconds, cpu = plant_time(np.random.default_rng(args.seed + 3))
    print(f"\nplant of 40 grains, 6 leaves, 3 stems: {seconds:.1f} s wall, {cpu:.1f} s CPU (target <= 15 s on 2 cores): "
          f"{'met' if seconds <= 15 else 'MISSED'}")


if __name__ == "__main__":
    main()

"""Trait extraction on generated organs with analytic truth (issue 5 targets).

Organs come from `ipens_plugin.synth.organs` (rice and wheat leaves, rice grains, wheat spikes,
stems), sampled area-uniformly at DENSITY points per cm^2. Prints, for each trait, the median
absolute relative error and R^2 against truth, clean and with realistic noise (isotropic Gaussian
jitter of sigma = 1 mm on every coordinate, and 20 % of the points dropped on one side: 40 % of
the points on one half, split by a random horizontal plane through the centroid), then the time
for one plant of 40 grains, 6 leaves and 3 stems.

    .venv/bin/python benchmarks/bench_traits.py [--n-leaves 32] [--n-grains 30] [--n-spikes 8]
"""

from __future__ import annotations

import argparse
import time
from typing import Dict, List, Tuple

import numpy as np

from ipens_plugin.evaluation.metrics import trait_errors
from ipens_plugin.synth import organs as og
from ipens_plugin.traits.table import compute_traits

DENSITY = 400.0
"""Surface samples per cm^2 (about 0.5 mm apart)."""
JITTER_CM = 0.1
DROP_FRACTION = 0.2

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


def run(organs: List[og.OrganMesh], rng: np.random.Generator, noisy: bool) -> Dict[str, Tuple[list, list]]:
    pairs: Dict[str, Tuple[list, list]] = {}
    for organ in organs:
        pts = sample(organ, rng)
        if noisy:
            pts = degrade(pts, rng)
        row = compute_traits(pts, organ.label, "cm")
        for name, key, truth_key in TRAITS[organ.label]:
            pred, true = pairs.setdefault(name, ([], []))
            value = row.get(key)
            pred.append(float(value) if value is not None else np.nan)
            true.append(organ.traits[truth_key])
    return pairs


def report(pairs: Dict[str, Tuple[list, list]], label: str) -> Dict[str, Dict[str, float]]:
    print(f"\n{label}")
    print(f"  {'trait':30s} {'n':>3s} {'med|rel|':>9s} {'R2':>7s} {'RMSE':>8s} {'missing':>7s}  target")
    out = {}
    for name, (pred, true) in pairs.items():
        pred_a, true_a = np.asarray(pred), np.asarray(true)
        ok = np.isfinite(pred_a)
        err = trait_errors(pred_a[ok], true_a[ok])
        med = float(np.median(np.abs(pred_a[ok] / true_a[ok] - 1.0))) if ok.any() else np.nan
        out[name] = {"median": med, "r2": err["r2"]}
        target = TARGETS.get(name)
        verdict = ""
        if target:
            hit = med <= target[0] and err["r2"] >= target[1] and ok.all()
            verdict = f"<= {target[0]:.0%}, R2 >= {target[1]}: {'met' if hit else 'MISSED'}"
        print(f"  {name:30s} {len(pred_a):3d} {med:9.2%} {err['r2']:7.3f} {err['rmse']:8.4f} {int((~ok).sum()):7d}  {verdict}")
    return out


def plant_time(rng: np.random.Generator) -> float:
    organs = ([og.make_grain(rng, axis=rng.normal(size=3)) for _ in range(40)]
              + [og.make_leaf(rng, "rice") for _ in range(6)] + [og.make_stem(rng, "rice") for _ in range(3)])
    clouds = [(sample(o, rng), o.label) for o in organs]
    compute_traits(clouds[0][0], "grain", "cm")  # imports (Open3D) outside the timing
    start = time.perf_counter()
    for pts, label in clouds:
        compute_traits(pts, label, "cm")
    return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n-leaves", type=int, default=32)
    parser.add_argument("--n-grains", type=int, default=30)
    parser.add_argument("--n-spikes", type=int, default=8)
    parser.add_argument("--n-stems", type=int, default=6)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    rng = np.random.default_rng(args.seed)
    organs = build_organs(args, rng)
    t0 = time.perf_counter()
    clean = report(run(organs, np.random.default_rng(args.seed + 1), noisy=False),
                   f"clean surface samples ({DENSITY:.0f} pts/cm^2)")
    noisy = report(run(organs, np.random.default_rng(args.seed + 2), noisy=True),
                   f"noisy: {JITTER_CM * 10:.0f} mm jitter, {DROP_FRACTION:.0%} dropped on one side")
    print(f"\n  (both passes took {time.perf_counter() - t0:.1f} s)")
    print("\ndegradation (noisy - clean)")
    for name in clean:
        if name in noisy:
            print(f"  {name:30s} median {clean[name]['median']:7.2%} -> {noisy[name]['median']:7.2%}   "
                  f"R2 {clean[name]['r2']:.3f} -> {noisy[name]['r2']:.3f}")
    seconds = plant_time(np.random.default_rng(args.seed + 3))
    print(f"\nplant of 40 grains, 6 leaves, 3 stems: {seconds:.1f} s (target <= 15 s on 2 cores): "
          f"{'met' if seconds <= 15 else 'MISSED'}")


if __name__ == "__main__":
    main()

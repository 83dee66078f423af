"""Traits of real labelled plants (issue 17): values for every leaf, time per plant, consistency.

Reads the development set in `../shared/data/real-plants/label3dmaize/` (kept out of the repository:
its licence differs; `--data` points elsewhere): maize from multi-view images (S1) and a handheld
scanner (S2), wheat, tomato and cucumber (S3), `x y z label` text, one id per organ. Id 1 is the
stem, every other id is treated as a leaf (as the issue counts them). Units are not documented;
assumed (from plant sizes and point spacings): millimetres everywhere except wheat, taken as
decimetres (it spans 4.7 units, 0.02 apart) and scaled to millimetres.

Prints:
- the share of leaves with >= 50 points that get an area, a length and a width (target >= 99 %),
  per folder, the methods used, and how many leaves curled tightly enough to be measured again at a finer voxel;
- the time of the whole trait table per plant (target <= 15 s);
- consistency: the median |relative change| of area, length and width of every such leaf at 50 % and
  25 % random subsampling (targets 3 % and 6 %) and with 1 mm Gaussian noise per coordinate (3 %), over
  `--draws` independent draws of every leaf (pooled; each draw's own medians beside them: one draw's median moved
  by up to 2 points from draw to draw, 1 mm noise area 3.7 % in one and 5.8 % in the next), also by the leaf's
  size (its points), with the signed median beside it;
- the two labellings of tomato and cucumber: organs labelled alike (point-set IoU >= 0.9) must agree
  within 5 %; organs that differ (a cucumber leaf with and without its petiole) are listed apart;
- with `--plots DIR`: the worst leaves (points, chart mesh, flattened points) as PNGs.

    .venv/bin/python benchmarks/bench_real_traits.py [--data DIR] [--folders S1-multiview ...] [--plots DIR]
"""

from __future__ import annotations

import argparse
import collections
import sys
import time
from pathlib import Path
from typing import Dict, List, Tuple

import numpy as np
from scipy.spatial import cKDTree
from tqdm import tqdm

from ipens_plugin.traits.preprocess import config_for
from ipens_plugin.traits.table import compute_traits, traits_rows

DEFAULT_DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "real-plants" / "label3dmaize"
FOLDERS = ("S1-multiview", "S2-scanner", "S3-other")
MM_PER_UNIT = {"wheat-r": 100.0}
"""Files not in millimetres (see the module docstring); every other file is taken as mm."""
MIN_LEAF_POINTS = 50
NOISE_MM = 1.0
TRAITS = ("area", "length", "width")
LABELLINGS = (("tomato-I-r", "tomato-ll-r"), ("cucumber-l-r", "cucumber-ll-r"))
ALIKE_IOU = 0.9


def load_plant(path: Path) -> Tuple[np.ndarray, np.ndarray]:
    """(points [N, 3] in mm, organ id [N]) of one `x y z label` file."""
    data = np.loadtxt(path)
    return data[:, :3] * MM_PER_UNIT.get(path.stem, 1.0), data[:, 3].astype(np.int32)


def labels_of(ids: np.ndarray) -> Dict[int, str]:
    return {int(i): ("stem" if i == 1 else "leaf") for i in np.unique(ids) if i > 0}


def has_values(row: Dict[str, object]) -> bool:
    return all(row.get(t) is not None for t in TRAITS)


def rel_change(a: Dict[str, object], b: Dict[str, object], trait: str, signed: bool = False) -> float:
    if a.get(trait) is None or b.get(trait) is None:
        return np.nan
    change = float(b[trait]) / float(a[trait]) - 1.0
    return change if signed else abs(change)


SIZE_BINS = (50, 200, 500, 1000, 3000)
"""Leaf sizes (points of the full leaf) the consistency is also broken down by: a subsampled small leaf is what moves."""


def coverage_and_time(plants: Dict[str, Tuple[str, np.ndarray, np.ndarray]]) -> Dict[str, Dict[int, dict]]:
    print(f"\nleaves with >= {MIN_LEAF_POINTS} points that get area, length and width; time per plant")
    rows_by_plant: Dict[str, Dict[int, dict]] = {}
    per_folder = collections.defaultdict(lambda: [0, 0])
    methods: collections.Counter = collections.Counter()
    leaf_voxel_mm = config_for("leaf", "mm")[0].voxel_size
    refined = 0
    times: List[float] = []
    cpu: List[float] = []
    for name, (folder, pts, ids) in plants.items():
        start, start_cpu = time.perf_counter(), time.process_time()
        rows = traits_rows(pts, ids, labels_of(ids), "mm", progress=False)
        times.append(time.perf_counter() - start)
        cpu.append(time.process_time() - start_cpu)
        rows_by_plant[name] = {int(r["id"]): r for r in rows}
        for r in rows:
            if r["label"] == "leaf" and r["n_points"] >= MIN_LEAF_POINTS:
                per_folder[folder][1] += 1
                per_folder[folder][0] += has_values(r)
                methods[r.get("method", "none")] += 1
                refined += 0.0 < float(r["voxel_size"]) < leaf_voxel_mm  # measured again finer: a tight curl
                if not has_values(r):
                    print(f"  no values: {name} id {r['id']} ({r['n_points']} points): {r.get('note')}")
    total = [sum(v[0] for v in per_folder.values()), sum(v[1] for v in per_folder.values())]
    for folder, (ok, n) in sorted(per_folder.items()):
        print(f"  {folder:14s} {ok:4d} / {n:4d} = {ok / max(n, 1):6.1%}")
    share = total[0] / max(total[1], 1)
    print(f"  {'all':14s} {total[0]:4d} / {total[1]:4d} = {share:6.1%}   target >= 99 %: {'met' if share >= 0.99 else 'MISSED'}")
    print(f"  methods: {dict(methods)}; measured again at a finer voxel for a tight curl: {refined}")
    slowest = list(plants)[int(np.argmax(times))]
    print(f"  time per plant: wall median {np.median(times):.1f} s, max {max(times):.1f} s ({slowest}); CPU median "
          f"{np.median(cpu):.1f} s, max {max(cpu):.1f} s; target <= 15 s: {'met' if max(times) <= 15 else 'MISSED'} "
          f"(wall; CPU time is what an unloaded machine would take, the wall time grows with other load)")
    return rows_by_plant


def finite_abs(changes: List[float]) -> np.ndarray:
    """|changes| without the leaves that lost a value."""
    c = np.abs(np.asarray(changes, dtype=np.float64))
    return c[np.isfinite(c)]


def consistency(plants: Dict[str, Tuple[str, np.ndarray, np.ndarray]], rows_by_plant: Dict[str, Dict[int, dict]],
                seed: int, draws: int) -> List[Tuple[float, str, int, str]]:
    """Median changes under subsampling and noise, pooled over `draws` draws of every leaf (draw d from seed + d);
    returns (worst change, plant, id, case) per leaf and draw."""
    cases = {"50 % subsample": (0.5, 0.0, 0.03), "25 % subsample": (0.25, 0.0, 0.06), "1 mm noise": (1.0, NOISE_MM, 0.03)}
    signed = {c: {t: [] for t in TRAITS} for c in cases}  # b / a - 1 per leaf and draw; the medians below read |.|
    per_draw = {c: {t: [] for t in TRAITS} for c in cases}  # each draw's median |change|
    sizes = {c: [] for c in cases}
    lost = collections.Counter()
    worst: List[Tuple[float, str, int, str]] = []
    leaves = [(name, tid, full, pts[ids == tid]) for name, (_, pts, ids) in plants.items()
              for tid, full in rows_by_plant[name].items()
              if full["label"] == "leaf" and full["n_points"] >= MIN_LEAF_POINTS and has_values(full)]
    for draw in range(draws):
        rng = np.random.default_rng(seed + draw)
        start = {c: len(signed[c]["area"]) for c in cases}
        for name, tid, full, organ in tqdm(leaves, desc=f"consistency, draw {draw + 1} of {draws}", unit="leaf"):
            for case, (keep, noise, _) in cases.items():
                sub = organ[rng.random(len(organ)) < keep] if keep < 1 else organ
                if noise:
                    sub = sub + rng.normal(scale=noise, size=sub.shape)
                row = compute_traits(sub, "leaf", "mm", tid)
                lost[case] += not has_values(row)
                sizes[case].append(len(organ))
                worst_here = 0.0
                for t in TRAITS:
                    c = rel_change(full, row, t, signed=True)
                    signed[case][t].append(c)
                    worst_here = max(worst_here, abs(c) if np.isfinite(c) else np.inf)
                worst.append((worst_here, name, tid, case))
        for case in cases:
            for t in TRAITS:
                per_draw[case][t].append(float(np.median(finite_abs(signed[case][t][start[case]:]))))
    print(f"\nconsistency: median |relative change| against the full leaf (90th percentile), leaves with values, "
          f"{draws} draw(s) of every leaf pooled (seeds {seed}-{seed + draws - 1})")
    for case, (_, _, target) in cases.items():
        parts = []
        hit = True
        for t in TRAITS:
            c = finite_abs(signed[case][t])
            med = float(np.median(c)) if len(c) else np.nan
            hit &= med <= target
            parts.append(f"{t} {med:6.2%} ({np.percentile(c, 90):6.1%})")
        print(f"  {case:15s} n={len(signed[case]['area']):4d} lost values {lost[case]:3d}  " + "  ".join(parts)
              + f"   target <= {target:.0%}: {'met' if hit else 'MISSED'}")
        print(f"  {'':15s} each draw: " + "  ".join(
            f"{t} " + " / ".join(f"{m:.2%}" for m in per_draw[case][t]) for t in TRAITS))
    print("  by the full leaf's points: median |change| (signed median)")
    for case in cases:
        n = np.asarray(sizes[case])
        for lo, hi in zip(SIZE_BINS, SIZE_BINS[1:] + (np.inf,)):
            inside = (n >= lo) & (n < hi)
            if not inside.any():
                continue
            parts = []
            for t in TRAITS:
                c = np.asarray(signed[case][t])[inside]
                c = c[np.isfinite(c)]
                parts.append(f"{t} {np.median(np.abs(c)):6.2%} ({np.median(c):+6.2%})" if len(c) else f"{t} -")
            print(f"    {case:15s} {lo:>5d}-{'' if hi == np.inf else int(hi) - 1:<5} n={int(inside.sum()):4d}  "
                  + "  ".join(parts))
    return worst


def labellings(plants: Dict[str, Tuple[str, np.ndarray, np.ndarray]], rows_by_plant: Dict[str, Dict[int, dict]]) -> None:
    print(f"\ntwo labellings of one plant: organs labelled alike (IoU >= {ALIKE_IOU}) must agree within 5 %; reach: how far"
          " the points only one labelling gives the organ lie from those both give it (mm, and as a share of its length)")
    worst_alike = 0.0
    for a, b in LABELLINGS:
        if a not in plants or b not in plants:
            continue
        (_, pa, ia), (_, pb, ib) = plants[a], plants[b]
        if len(pa) != len(pb) or not np.allclose(pa, pb):
            print(f"  {a} / {b}: not the same points, skipped")
            continue
        for tid in np.unique(ia):
            if tid <= 1:
                continue
            sel = ia == tid
            other, counts = np.unique(ib[sel], return_counts=True)
            match = int(other[np.argmax(counts)])
            iou = counts.max() / float((sel | (ib == match)).sum())
            if match <= 1:
                continue
            ra, rb = rows_by_plant[a][int(tid)], rows_by_plant[b][match]
            diffs = [rel_change(ra, rb, t) for t in TRAITS]
            reach_mm = labelling_reach(pa, sel, ib == match)
            lengths = [r.get("length") for r in (ra, rb) if r.get("length") is not None]
            reach_share = reach_mm / float(np.mean(lengths)) if lengths else np.nan
            alike = iou >= ALIKE_IOU
            if alike:
                worst_alike = max(worst_alike, max(d if np.isfinite(d) else np.inf for d in diffs))
            print(f"  {'alike' if alike else 'differ':6s} {a} {tid:2d} ~ {b} {match:2d}  IoU {iou:.2f}  "
                  + "  ".join(f"{t} {d:6.1%}" for t, d in zip(TRAITS, diffs))
                  + f"  reach {reach_mm:5.2f} mm ({reach_share:.1%})")
    print(f"  worst change on organs labelled alike: {worst_alike:.1%}; target <= 5 %: {'met' if worst_alike <= 0.05 else 'MISSED'}")


def labelling_reach(points: np.ndarray, in_a: np.ndarray, in_b: np.ndarray) -> float:
    """Farthest distance of a point in one labelling's organ only from the points both labellings give it (0 if none)."""
    shared, only = in_a & in_b, in_a ^ in_b
    if not only.any() or not shared.any():
        return 0.0
    return float(cKDTree(points[shared]).query(points[only])[0].max())


def plot_worst(plants: Dict[str, Tuple[str, np.ndarray, np.ndarray]], worst: List[Tuple[float, str, int, str]],
               out_dir: Path, n: int) -> None:
    """Points, chart mesh and flattening of the `n` leaves whose traits changed most (one PNG each; leaves that lost
    their values when subsampled are counted in the consistency table, not drawn)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ipens_plugin.traits.leaf import arap_flatten, midrib_chart
    from ipens_plugin.traits.leaf_surface import LEAF_ALPHA_SPACINGS
    from ipens_plugin.traits.length import centerline
    from ipens_plugin.traits.meshing import sheet_alpha_mesh
    from ipens_plugin.traits.preprocess import (config_for, mean_spacing, preprocess, project_to_local_planes,
                                                voxel_downsample)

    out_dir.mkdir(parents=True, exist_ok=True)
    seen = set()
    for change, name, tid, case in sorted((w for w in worst if np.isfinite(w[0])), reverse=True):
        if (name, tid) in seen or len(seen) >= n:
            continue
        seen.add((name, tid))
        _, pts, ids = plants[name]
        raw = pts[ids == tid]
        config, _ = config_for("leaf", "mm")
        p = voxel_downsample(project_to_local_planes(preprocess(raw, config)), config.voxel_size)
        spacing = mean_spacing(p)
        line = centerline(p, spacing)
        chart = midrib_chart(p, line, max(3 * spacing, line.length / 100)).uv
        _, faces = sheet_alpha_mesh(p, chart, LEAF_ALPHA_SPACINGS * spacing)
        uv = arap_flatten(p, faces, chart).uv
        centred = p - p.mean(axis=0)
        axes = np.linalg.svd(centred, full_matrices=False)[2]
        xy = centred @ axes[:2].T
        fig, ax = plt.subplots(1, 3, figsize=(15, 4.5))
        ax[0].scatter(xy[:, 0], xy[:, 1], s=3, c=centred @ axes[2], cmap="coolwarm")
        ax[0].set_title(f"{name} id {tid}: {len(raw)} points (PCA view, colour = depth)")
        ax[1].triplot(xy[:, 0], xy[:, 1], faces, lw=0.3)
        ax[1].plot(*((line.curve - p.mean(axis=0)) @ axes[:2].T).T, "r-", lw=1)
        ax[1].set_title("chart mesh (repaired) and midrib, PCA view")
        ax[2].triplot(uv[:, 0], uv[:, 1], faces, lw=0.3)
        ax[2].set_title(f"ARAP flattening; worst change {change:.0%} ({case})")
        for a in ax:
            a.set_aspect("equal")
        fig.tight_layout()
        fig.savefig(out_dir / f"traits_real_{name}_{tid}.png", dpi=110)
        plt.close(fig)
    print(f"\nplots of the {len(seen)} worst leaves in {out_dir}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=DEFAULT_DATA, help="label3dmaize folder of the development set")
    parser.add_argument("--folders", nargs="+", default=list(FOLDERS))
    parser.add_argument("--no-consistency", action="store_true", help="only coverage and time (fast)")
    parser.add_argument("--plots", type=Path, default=None, help="write PNGs of the worst leaves here")
    parser.add_argument("--n-plots", type=int, default=6)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--draws", type=int, default=3, help="independent draws of every leaf's subsamples and noise")
    args = parser.parse_args()
    if args.draws < 1:
        sys.exit(f"bench_real_traits: --draws must be at least 1 (got {args.draws})")
    data = args.data.resolve()
    if not data.is_dir():
        sys.exit(f"bench_real_traits: no development set at {data} (pass --data; see docs/traits.md)")
    plants: Dict[str, Tuple[str, np.ndarray, np.ndarray]] = {}
    for folder in args.folders:
        for path in sorted((data / folder).glob("*.txt")):
            pts, ids = load_plant(path)
            plants[path.stem] = (folder, pts, ids)
    if not plants:
        sys.exit(f"bench_real_traits: no *.txt plants under {data} in {args.folders}")
    print(f"{len(plants)} plants from {data}")
    rows_by_plant = coverage_and_time(plants)
    labellings(plants, rows_by_plant)
    if not args.no_consistency:
        worst = consistency(plants, rows_by_plant, args.seed, args.draws)
        if args.plots:
            plot_worst(plants, worst, args.plots, args.n_plots)


if __name__ == "__main__":
    main()

"""`ipens-eval EXPORT SCENE --output OUT`: score an instance export against a generated scene's truth.

EXPORT: a folder with instances.ply + instances.json (docs/formats.md §4) and, if present, traits.csv
(otherwise the traits are computed). SCENE: a folder from `ipens-synth` with gt/surface.ply
(x y z, red green blue, instance) and gt/instances.json ({"units", "instances": [{"id", "class",
"traits"}]}). Predicted ids are the prompts' target ids, which are the scene's instance ids; rows
are matched by id. An id the cloud carries no label for takes the scene's class for its trait rule, so
`ipens-eval SCENE/gt/surface.ply SCENE` scores the trait estimators alone, on the true organ points.

Writes OUT/segmentation.csv (per class and per instance: IoU, precision, recall, F1, like the
paper's Tables 5-6), OUT/traits_eval.csv (RMSE, MAE, R^2, median relative error per trait and
class), OUT/trait_pairs.csv (every predicted/true pair) and OUT/traits_scatter.png (predicted vs
true), and prints the two tables.

The export's targets (the ids its instances.json lists or its cloud carries) are the organs that had
prompts; an organ with none is never segmented by any 2D segmenter. So segmentation.csv has a second
set of class rows, level `targets`, scored over the class's targets only, and traits_eval.csv counts
the organs that were no target (`n_untargeted`) apart from the targets that got no value
(`n_missing`): on the README demo's scene 39 of 51 grains show too few pixels on the key frames to be
clicked, and counted with the rest they hid how well the clicked ones came out.
"""

from __future__ import annotations

import csv
import io
import json
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np
import tyro

from ipens_plugin.cli import run_command
from ipens_plugin.formats.atomic import atomic_path, atomic_write_text
from ipens_plugin.evaluation.metrics import class_scores, instance_scores, point_set_scores, trait_errors
from ipens_plugin.formats.instances import UNKNOWN_LABEL, PlyError, read_labelled_cloud, read_ply_vertices
from ipens_plugin.formats.traits_csv import read_traits_csv
from ipens_plugin.traits.table import organ_rule

TRAITS = ("length", "width", "area", "volume")
OUTPUTS = ("segmentation.csv", "traits_eval.csv", "trait_pairs.csv", "traits_scatter.png")


@dataclass
class EvalArgs:
    """Compare an instance export (and its traits) with a generated scene's ground truth."""

    export: tyro.conf.Positional[Path]
    """Export folder: instances.ply + instances.json [+ traits.csv]."""
    scene: tyro.conf.Positional[Path]
    """Scene folder written by ipens-synth (gt/surface.ply, gt/instances.json)."""
    output: Path = Path("eval")
    """Folder for the tables and the plot."""
    tol: float = 0.5
    """Nearest-neighbour matching distance between predicted and true points (dataset units)."""
    overwrite: bool = False
    quiet: bool = False


def load_truth_meta(scene: Path) -> Tuple[Dict[int, str], Dict[int, Dict[str, float]], str]:
    """(class by id, traits by id, units) of a scene's gt/instances.json."""
    meta_path = Path(scene) / "gt" / "instances.json"
    if not meta_path.is_file():
        raise FileNotFoundError(f"{meta_path} does not exist (is {scene} an ipens-synth scene?)")
    try:
        meta = json.loads(meta_path.read_text())
        classes = {int(i["id"]): str(i["class"]) for i in meta["instances"]}
        traits = {int(i["id"]): {k: float(v) for k, v in (i.get("traits") or {}).items()} for i in meta["instances"]}
    except (ValueError, KeyError, TypeError) as err:
        raise ValueError(f"{meta_path}: not a ground-truth instances.json ({err})") from err
    return classes, traits, str(meta.get("units", "unit"))


def load_truth(scene: Path) -> Tuple[np.ndarray, np.ndarray, Dict[int, str], Dict[int, Dict[str, float]], str]:
    """(points, instance, class by id, traits by id, units) of a scene's gt/."""
    classes, traits, units = load_truth_meta(scene)
    ply_path = Path(scene) / "gt" / "surface.ply"
    if not ply_path.is_file():
        raise FileNotFoundError(f"{ply_path} does not exist (is {scene} an ipens-synth scene?)")
    fields = read_ply_vertices(ply_path)
    if "instance" not in fields:
        raise PlyError(f"{ply_path}: no instance field")
    points = np.stack([fields["x"], fields["y"], fields["z"]], 1).astype(np.float64)
    return points, fields["instance"].astype(np.int64), classes, traits, units


def _table(header: List[str], rows: List[List[object]]) -> str:
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(header)
    for r in rows:
        writer.writerow([f"{v:.4f}" if isinstance(v, float) else v for v in r])
    return buf.getvalue()


def _pretty(header: List[str], rows: List[List[object]]) -> str:
    cells = [header] + [[f"{v:.3f}" if isinstance(v, float) else str(v) for v in r] for r in rows]
    widths = [max(len(c[i]) for c in cells) for i in range(len(header))]
    return "\n".join("  ".join(c[i].rjust(widths[i]) for i in range(len(header))) for c in cells)


def scatter_plot(path: Path, pairs: List[Tuple[str, str, int, float, float]]) -> None:
    """Predicted vs true per trait (one panel each), coloured by class, with the y = x line."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    traits = [t for t in TRAITS if any(p[0] == t for p in pairs)] or ["length"]
    fig, axes = plt.subplots(1, len(traits), figsize=(4.2 * len(traits), 4.0), squeeze=False)
    for ax, trait in zip(axes[0], traits):
        sel = [p for p in pairs if p[0] == trait]
        for cls in sorted({p[1] for p in sel}):
            xs = [p[4] for p in sel if p[1] == cls]
            ys = [p[3] for p in sel if p[1] == cls]
            ax.scatter(xs, ys, s=18, label=cls, alpha=0.8)
        if sel:
            lo = min(min(p[3] for p in sel), min(p[4] for p in sel))
            hi = max(max(p[3] for p in sel), max(p[4] for p in sel))
            ax.plot([lo, hi], [lo, hi], "k--", lw=1)
            err = trait_errors(np.array([p[3] for p in sel]), np.array([p[4] for p in sel]))
            ax.set_title(f"{trait}: R²={err['r2']:.3f}, RMSE={err['rmse']:.3g}")
            ax.legend(fontsize=8)
        ax.set_xlabel("true")
        ax.set_ylabel("predicted")
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=110)
    plt.close(fig)


def run(args: EvalArgs) -> int:
    out = Path(args.output)
    if not args.overwrite and any((out / name).exists() for name in OUTPUTS):
        raise FileExistsError(f"{out} already holds evaluation results; pass --overwrite to replace them")
    true_pts, true_inst, classes, true_traits, units = load_truth(args.scene)
    pred = read_labelled_cloud(args.export)
    ids = sorted(set(classes) | {int(i) for i in pred.labels_by_id})
    class_of = {i: classes.get(i, organ_rule(pred.labels_by_id.get(i, "unknown"))) for i in ids}
    same_points = len(pred.points) == len(true_pts) and np.allclose(pred.points, true_pts, atol=1e-5)
    if same_points:
        per_instance = instance_scores(pred.instance, true_inst, ids)
    else:
        per_instance = point_set_scores(pred.points, pred.instance, true_pts, true_inst, args.tol, ids)
    targets = {int(i) for i in pred.labels_by_id}
    seg_header = ["level", "name", "class", "n_instances", "iou", "precision", "recall", "f1", "miou", "mf1"]
    seg_rows: List[List[object]] = []
    for level, scored in (("class", per_instance), ("targets", {i: s for i, s in per_instance.items() if i in targets})):
        for cls, s in class_scores(scored, class_of).items():
            seg_rows.append([level, cls, cls, int(s["n_instances"]), s["iou"], s["precision"], s["recall"], s["f1"],
                             s["miou"], s["mf1"]])
    for i, s in per_instance.items():
        seg_rows.append(["instance", i, class_of[i], 1, s["iou"], s["precision"], s["recall"], s["f1"], "", ""])

    traits_csv = Path(args.export) / "traits.csv" if Path(args.export).is_dir() else Path(args.export).parent / "traits.csv"
    if traits_csv.is_file():
        rows = read_traits_csv(traits_csv)
    else:
        from ipens_plugin.traits.table import traits_rows

        labels = {i: classes.get(i, label) if label == UNKNOWN_LABEL else label for i, label in pred.labels_by_id.items()}
        rows = traits_rows(pred.points, pred.instance, labels, pred.units, progress=not args.quiet)
    predicted = {int(r["id"]): r for r in rows}
    pairs: List[Tuple[str, str, int, float, float]] = []
    for i in ids:
        row = predicted.get(i)
        for trait, true_value in true_traits.get(i, {}).items():
            if trait not in TRAITS:
                continue
            value = row.get(trait) if row else None
            pairs.append((trait, class_of[i], i, float(value) if value is not None else float("nan"), true_value))
    tr_header = ["trait", "class", "n", "n_missing", "n_untargeted", "rmse", "mae", "r2", "median_rel"]
    tr_rows: List[List[object]] = []
    for trait in TRAITS:
        for cls in sorted({p[1] for p in pairs if p[0] == trait}) + ["all"]:
            sel = [p for p in pairs if p[0] == trait and (cls == "all" or p[1] == cls)]
            if not sel:
                continue
            e = trait_errors(np.array([p[3] for p in sel]), np.array([p[4] for p in sel]))
            untargeted = sum(p[2] not in targets for p in sel)
            tr_rows.append([trait, cls, int(e["n"]), len(sel) - int(e["n"]) - untargeted, untargeted, e["rmse"],
                            e["mae"], e["r2"], e["median_rel"]])
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "segmentation.csv", _table(seg_header, seg_rows))
    atomic_write_text(out / "traits_eval.csv", _table(tr_header, tr_rows))
    atomic_write_text(out / "trait_pairs.csv", _table(["trait", "class", "id", "predicted", "true"],
                                                       [list(p) for p in pairs]))
    scatter_plot(out / "traits_scatter.png", [p for p in pairs if np.isfinite(p[3])])
    if not args.quiet:
        matching = "shared points" if same_points else f"nearest neighbour within {args.tol} {units}"
        print(f"segmentation ({matching}):")
        print(_pretty(seg_header[1:], [r[1:] for r in seg_rows if r[0] == "class"]))
        print("\nsegmentation of the targets alone (the organs that had prompts):")
        print(_pretty(seg_header[1:], [r[1:] for r in seg_rows if r[0] == "targets"]))
        print(f"\ntraits ({units}):")
        print(_pretty(tr_header, tr_rows))
        print(f"\nipens-eval: wrote {', '.join(OUTPUTS)} to {out}", file=sys.stderr)
    return 0


def main(argv: Optional[Sequence[str]] = None) -> int:
    errors = (PlyError, FileExistsError, FileNotFoundError, ValueError)
    return run_command("ipens-eval", EvalArgs, run, errors, argv, __doc__)


def entrypoint() -> None:
    sys.exit(main())


if __name__ == "__main__":
    entrypoint()

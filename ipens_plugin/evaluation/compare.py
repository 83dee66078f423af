"""`ipens-compare SCENE NAME=EVAL ...`: the accuracy of several runs on one generated scene, side by side.

The demo lifts the same trained field twice, once from masks its weight-free segmenter grew from the
recorded clicks and once from the scene's true 2D masks (what a perfect 2D segmenter such as SAM2
would hand the pipeline), and scores both with `ipens-eval`. This prints the two scores next to each
other with the organs' widths in pixels, and says, class by class, which half of the pipeline
limits the result: the 2D masks (the true masks do much better) or the field and lifting (even the
true masks do not). Given a row of the scene's true organ points (every class at IoU 1: `ipens-eval
SCENE/gt/surface.ply SCENE`), it also says, trait by trait, whether each other row's error is the trait
estimator's or the organs' reconstruction's. Organs without prompts are no target of any segmenter: how
many each class has is printed, its IoU over the targets alone beside the one over all organs, and the
verdicts are judged on the targets (on the demo's scene 39 of 51 grains were never clicked). EVAL folders
are `ipens-eval --output` folders (segmentation.csv, traits_eval.csv).
"""

from __future__ import annotations

import csv
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np
import tyro
from skimage.morphology import skeletonize

from ipens_plugin.cli import run_command
from ipens_plugin.evaluation.evaluate import load_truth_meta
from ipens_plugin.formats.label_images import read_label_png

MASKS_GAP_IOU = 0.15
"""A class whose IoU with the true masks beats the first row's by this much is limited by the 2D masks."""
FIELD_LIMIT_IOU = 0.5
"""A class whose IoU stays below this even with the true masks is limited by the field and lifting."""


@dataclass
class CompareArgs:
    """Print several runs' accuracy on one generated scene side by side."""

    scene: tyro.conf.Positional[Path]
    """Scene folder written by ipens-synth (gt/masks, gt/instances.json)."""
    rows: tyro.conf.Positional[List[str]]
    """NAME=EVAL_DIR for each run, first the one to explain (e.g. "clicks=out/eval")."""


def organ_widths_px(scene: Path, every: int = 4) -> Dict[str, float]:
    """Median width in pixels of each organ class in the scene's true masks (area / skeleton length of each
    organ in every `every`-th frame): what the field must resolve."""
    class_of, _, _ = load_truth_meta(scene)
    widths: Dict[str, List[float]] = {}
    for path in sorted((Path(scene) / "gt" / "masks").glob("*.png"))[::every]:
        labels = read_label_png(path)
        for organ in np.unique(labels[labels > 0]):
            mask = labels == organ
            length = int(skeletonize(mask).sum())
            if length and int(organ) in class_of:
                widths.setdefault(class_of[int(organ)], []).append(float(mask.sum()) / length)
    return {name: float(np.median(values)) for name, values in sorted(widths.items())}


def _read_rows(path: Path) -> List[Dict[str, str]]:
    with open(path, newline="") as handle:
        return list(csv.DictReader(handle))


def _columns(path: Path) -> List[str]:
    """The header of a CSV file (also where it has no rows)."""
    with open(path, newline="") as handle:
        return list(csv.DictReader(handle).fieldnames or [])


def class_iou(eval_dir: Path, level: str = "class") -> Dict[str, float]:
    """Class -> 3D IoU from an ipens-eval folder: over all organs (level "class") or the targets alone ("targets")."""
    return {r["class"]: float(r["iou"]) for r in _read_rows(Path(eval_dir) / "segmentation.csv") if r["level"] == level}


def class_targets(eval_dir: Path) -> Dict[str, Tuple[int, int]]:
    """Class -> (targets, organs) from an ipens-eval folder: how many of the class's organs had prompts."""
    counts: Dict[str, Dict[str, int]] = {}
    for r in _read_rows(Path(eval_dir) / "segmentation.csv"):
        if r["level"] in ("class", "targets"):
            counts.setdefault(r["class"], {"targets": 0})[r["level"]] = int(r["n_instances"])
    return {name: (c["targets"], c["class"]) for name, c in counts.items()}


def trait_median_errors(eval_dir: Path) -> Dict[Tuple[str, str], Tuple[float, int, int]]:
    """(trait, class) -> (median relative error, organs measured, targets without a value) from an ipens-eval
    folder; organs that were no target are not counted."""
    out = {}
    for r in _read_rows(Path(eval_dir) / "traits_eval.csv"):
        if r["class"] != "all":
            out[(r["trait"], r["class"])] = (float(r["median_rel"]), int(r["n"]), int(r["n_missing"]))
    return out


def limiting_parts(first: Dict[str, float], truth: Dict[str, float], widths: Dict[str, float],
                   targets: Dict[str, Tuple[int, int]]) -> List[str]:
    """One line per class saying what limits the first row's IoU over its targets, judged against the true-mask
    row's, after how many organs had no prompt (`targets`: class -> (targets, organs) of the first row)."""
    lines = []
    for name in sorted(set(first) | set(targets)):
        prompted, organs = targets.get(name, (0, 0))
        if prompted < organs:
            lines.append(f"  {name:<8} {organs - prompted} of {organs} have no prompt (ipens-synth clicks the organs that "
                         "show enough pixels on its key frames), so no segmenter looks for them"
                         + (f"; on its {prompted} targets:" if prompted else ""))
        if not prompted:
            continue
        ours, best = first.get(name, float("nan")), truth.get(name, float("nan"))
        width = f"{widths[name]:.1f} px wide" if name in widths else "width unknown"
        if best - ours >= MASKS_GAP_IOU:
            why = (f"the 2D masks: true masks reach {best:.2f}; a better 2D segmenter (--pipeline.segmenter sam2 "
                   "with a checkpoint, docs/segmenters.md) closes this gap")
        elif best < FIELD_LIMIT_IOU:
            why = (f"the radiance field and lifting: even true masks reach only {best:.2f} for organs {width} "
                   "(the CPU field does not resolve them; more pixels per organ or training longer does)")
        else:
            why = "neither half by much: both rows agree"
        lines.append(f"  {name:<8} IoU {ours:.2f} ({width}) is limited by {why}")
    return lines


EXACT_IOU = 0.999
"""A row whose every class has this IoU scored the true organ points themselves: its trait errors are the
estimators' own."""
ESTIMATOR_LIMIT = 0.1
"""A trait whose error on the true organ points is above 10 % is limited by its estimator too."""


def trait_limits(row: Dict[Tuple[str, str], Tuple[float, int, int]],
                 exact: Dict[Tuple[str, str], Tuple[float, int, int]]) -> List[str]:
    """One line per trait saying whether a row's error is the estimator's or the organ clouds', judged against a
    row of the true organ points."""
    lines = []
    for key in sorted(set(row) & set(exact)):
        (ours, measured, _), (best, exact_measured, _) = row[key], exact[key]
        if not measured or not exact_measured:
            continue
        if best > ESTIMATOR_LIMIT:
            why = f"the trait estimator too: {100 * best:.0f} % even on the true organ points"
        elif ours > 2 * best:
            why = f"the organ clouds (2D masks, field, lifting), not the estimator: {100 * best:.0f} % on the true organ points"
        else:
            why = f"neither by much: {100 * best:.0f} % on the true organ points"
        lines.append(f"  {key[1]} {key[0]}: {100 * ours:.0f} % is limited by {why}")
    return lines


def report(scene: Path, rows: Sequence[Tuple[str, Path]]) -> str:
    """The side-by-side text."""
    widths = organ_widths_px(scene)
    ious = [class_iou(path) for _, path in rows]
    target_ious = [class_iou(path, "targets") for _, path in rows]
    targets = [class_targets(path) for _, path in rows]
    traits = [trait_median_errors(path) for _, path in rows]
    names = [name for name, _ in rows]
    column = max(16, *(len(n) for n in names)) + 2
    classes = sorted(set().union(*ious))

    def block(title: str, cell) -> List[str]:
        return [title.ljust(24) + "".join(n.rjust(column) for n in names),
                *(f"  {name}".ljust(24) + "".join(cell(k, name).rjust(column) for k in range(len(rows)))
                  for name in classes)]

    lines = ["Organ widths in the images (median, px): " + ", ".join(f"{k} {v:.1f}" for k, v in widths.items()), ""]
    lines += block("Organs with prompts", lambda k, name: "{} of {}".format(*targets[k].get(name, (0, 0))))
    lines += [""] + block("3D segmentation IoU", lambda k, name: f"{ious[k].get(name, float('nan')):.3f}")
    lines += [""] + block("... of the targets alone", lambda k, name: f"{target_ious[k].get(name, float('nan')):.3f}")
    lines.append("")
    lines.append("Trait median |error|".ljust(24) + "".join(n.rjust(column) for n in names))
    for key in sorted(set().union(*traits)):
        cells = []
        for table in traits:
            error, measured, missing = table.get(key, (float("nan"), 0, 0))
            value = f"{100 * error:.0f} %" if measured else "-"
            cells.append((value + (f" ({missing} none)" if missing else "")).rjust(column))
        lines.append(f"  {key[1]} {key[0]}".ljust(24) + "".join(cells))
    lines.append("  (of the targets; none: targets without a value)")
    if len(rows) > 1:
        lines += ["", f"What limits '{names[0]}':",
                  *limiting_parts(target_ious[0], target_ious[1], widths, targets[0])]
    exact = next((k for k, iou in enumerate(ious) if iou and min(iou.values()) >= EXACT_IOU), None)
    if exact is not None:
        for k, name in enumerate(names):
            if k != exact:
                lines += ["", f"What limits the traits of '{name}':", *trait_limits(traits[k], traits[exact])]
    return "\n".join(lines)


def run(args: CompareArgs) -> int:
    rows = []
    for row in args.rows:
        name, sep, path = row.partition("=")
        if not sep or not name or not path:
            raise ValueError(f"ipens-compare: a row is NAME=EVAL_DIR, not {row!r}")
        for table in ("segmentation.csv", "traits_eval.csv"):
            if not (Path(path) / table).is_file():
                raise FileNotFoundError(f"ipens-compare: {Path(path) / table} is missing (run ipens-eval --output {path})")
        if "n_untargeted" not in _columns(Path(path) / "traits_eval.csv"):
            raise ValueError(f"ipens-compare: {path} does not count the organs without prompts apart (an older "
                             f"ipens-eval wrote it): run ipens-eval --output {path} --overwrite")
        rows.append((name, Path(path)))
    print(report(args.scene, rows))
    return 0


def main(argv: Optional[Sequence[str]] = None) -> int:
    return run_command("ipens-compare", CompareArgs, run, (FileNotFoundError, ValueError), argv, __doc__)


def entrypoint() -> None:
    sys.exit(main())


if __name__ == "__main__":
    entrypoint()

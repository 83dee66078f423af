"""Lifting into the N-channel grid: 3D accuracy per class and speed, on generated rice and wheat.

The ground-truth-mask rows train their field with those masks, as `ns-train ... --pipeline.segmenter
masks` does (rays drawn on the targets, their opacity in the plant's box; docs/how-it-works.md "Training");
the weight-free rows use a field trained without masks, as the weight-free segmenter's runs do.

Accuracy follows the paper's protocol: the exported point cloud is labelled by IPENS and,
independently, by the truth (each exported point takes the instance of the nearest
ground-truth surface sample within 0.5 cm, else none); IoU, precision, recall and F1 are
counted on those points per instance and summed per class (Tables 5-6).

Targets (issues 4 and 21):
- `masks` segmenter fed ground-truth masks: IoU >= 0.85 leaf/stem/panicle, >= 0.60 grain, and no
  prompted target exported empty, also on `rice-high` (60 portrait frames of 300x400 px whose
  panicle stands at the top edge, `ipens-synth --framing high`).
- weight-free segmenter from the recorded prompts: mIoU(grain, leaf, stem) >= 0.64 on rice,
  mIoU(panicle, leaf, stem) >= 0.90 on wheat.
- speed, one run, same scene: linear >= 10x faster than SGD; 16 targets <= 1.5x the time
  of 1 target; lifting <= 2x one no-grad render pass over the same rays.

    .venv/bin/python benchmarks/bench_lifting.py [--steps 3000] [--scenes rice wheat rice-high]
        [--skip-weightfree | --only-weightfree] [--skip-timing] [--refine-min-gain 0.3] [--compare-every-ray]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Dict, List, Optional

import numpy as np
import torch

from trained_scene import scene, trained_pipeline
from ipens_plugin.surface.refine import DepthRefinement
from ipens_plugin.evaluation.evaluate import load_truth, load_truth_meta
from ipens_plugin.surface.export import collect_instance_points
from ipens_plugin.evaluation.metrics import class_scores, instance_scores, transfer_labels
from ipens_plugin.pipeline import IPENSPipeline, rays_through_box
from ipens_plugin.formats.prompts import FramePrompt, PromptSet, TargetPrompts, load_prompts, save_prompts
from ipens_plugin.formats.label_images import read_label_png

PAPER_CLASSES = {"rice": ("grain", "leaf", "stem"), "wheat": ("panicle", "leaf", "stem")}
SCENES: Dict[str, Dict] = {
    "rice": dict(species="rice", frames=48, width=320, height=240),
    "wheat": dict(species="wheat", frames=48, width=320, height=240),
    "rice-high": dict(species="rice", frames=60, width=300, height=400, framing="high"),
}
"""The benchmark's scenes: trained_scene.scene arguments."""


def prompts_for_all_instances(data: Path, classes: Dict[int, str]) -> PromptSet:
    """One target per ground-truth instance, prompted by one pixel of its mask on a frame where it shows."""
    frames = sorted((data / "gt" / "masks").glob("*.png"))
    stems = [p.stem for p in frames]
    meta = json.loads((data / "transforms.json").read_text())
    order = {Path(f["file_path"]).stem: i for i, f in enumerate(meta["frames"])}
    targets: List[TargetPrompts] = []
    found: Dict[int, FramePrompt] = {}
    for stem, path in zip(stems, frames):
        labels = read_label_png(path)
        for tid in np.unique(labels):
            if tid == 0 or int(tid) in found or int(tid) not in classes:
                continue
            ys, xs = np.nonzero(labels == tid)
            k = len(xs) // 2
            found[int(tid)] = FramePrompt(
                frame_index=order[stem], points_px=np.array([[xs[k], ys[k]]], np.float32), point_labels=np.array([1])
            )
    for tid in sorted(found):
        targets.append(TargetPrompts(id=tid, label=classes[tid], prompts=(found[tid],)))
    return PromptSet(targets=tuple(targets))


def scores_3d(
    pipeline: IPENSPipeline, data: Path, refinement: Optional[DepthRefinement] = DepthRefinement.in_cm(per_cm=1.0)
) -> Dict[str, Dict[str, float]]:
    """Per-class scores of the export (default: `ns-export ipens-instances`'s default depth refinement; None: off),
    with `n_empty`: the class's prompted targets exported with no points."""
    truth_points, truth_instance, classes, _, _ = load_truth(data)
    exported = collect_instance_points(pipeline.views, pipeline.model.mask_grid, stride=2, refinement=refinement,
                                       view_masks=pipeline.view_masks())
    truth_at_points = transfer_labels(exported.points, truth_points, truth_instance, tol=0.5)
    ids = sorted(set(pipeline.model.mask_grid.target_ids))
    per_class = class_scores(instance_scores(exported.instance, truth_at_points, ids), classes)
    for cls, scores in per_class.items():
        scores["n_empty"] = sum(1 for i in ids if classes.get(i) == cls and not (exported.instance == i).any())
    return per_class


def print_scores(title: str, per_class: Dict[str, Dict[str, float]], targets: Dict[str, float]) -> None:
    print(f"  {title}")
    print(f"    {'class':8s} {'n':>4s} {'empty':>5s} {'IoU':>6s} {'P':>6s} {'R':>6s} {'F1':>6s} {'mIoU':>6s}  target")
    for cls, s in per_class.items():
        goal = targets.get(cls)
        mark = "" if goal is None else f"IoU >= {goal:.2f} {'met' if s['iou'] >= goal else 'MISSED'}"
        if goal is not None:
            mark += f", none empty {'met' if s['n_empty'] == 0 else 'MISSED'}"
        print(
            f"    {cls:8s} {int(s['n_instances']):4d} {int(s['n_empty']):5d} {s['iou']:6.3f} {s['precision']:6.3f} "
            f"{s['recall']:6.3f} {s['f1']:6.3f} {s['miou']:6.3f}  {mark}"
        )


def timed_lift(pipeline: IPENSPipeline, prompts: PromptSet, method: str) -> float:
    """Seconds of lifting alone; the masks (from the cache) are attached for exactly these targets first."""
    pipeline.datamanager.attach_masks(pipeline.segment(prompts), prompts.ids)
    pipeline.config.lifting.method = method
    start = time.perf_counter()
    pipeline.lift(prompts)
    return time.perf_counter() - start


def render_pass_seconds(pipeline: IPENSPipeline) -> float:
    """One no-grad render pass (rgb, depth, ...) over every ray through the grid's box: the rays lifting would
    visit with `--pipeline.lifting.far-ray-stride 1` (by default it renders only a subset of them)."""
    cameras = pipeline.datamanager.train_dataset.cameras.to(pipeline.device)
    chunk = pipeline.config.lifting.chunk_rays
    aabb = pipeline.grid_aabb().to(pipeline.device)
    pipeline.model.eval()
    start = time.perf_counter()
    with torch.no_grad():
        for index in range(len(cameras)):
            if (pipeline.datamanager.camera_labels(index) < 0).all():
                continue
            bundle = cameras.generate_rays(camera_indices=index, keep_shape=False)
            bundle = bundle[torch.nonzero(rays_through_box(bundle.origins, bundle.directions, aabb))[:, 0]]
            for first in range(0, len(bundle), chunk):
                pipeline.model.get_outputs(pipeline.model.collider(bundle[first : first + chunk]))
    return time.perf_counter() - start


def subset(prompts: PromptSet, n: int) -> PromptSet:
    return PromptSet(targets=prompts.targets[:n])


def print_timings(pipeline: IPENSPipeline, everything: PromptSet) -> None:
    """The speed targets, all measured in this one process on the same scene."""
    linear_all = timed_lift(pipeline, everything, "linear")
    sgd_all = timed_lift(pipeline, everything, "sgd")
    n_many = min(16, len(everything.targets))
    one = timed_lift(pipeline, subset(everything, 1), "linear")
    many = timed_lift(pipeline, subset(everything, n_many), "linear")
    floor = render_pass_seconds(pipeline)
    print(f"  speed ({len(everything.targets)} targets): linear {linear_all:.1f} s, SGD {sgd_all:.1f} s "
          f"-> {sgd_all / linear_all:.1f}x (target >= 10x)")
    print(f"  1 target {one:.1f} s, {n_many} targets {many:.1f} s -> {many / one:.2f}x (target <= 1.5x)")
    print(f"  no-grad render pass over the same rays {floor:.1f} s; lifting / render = {linear_all / floor:.2f} "
          f"(target <= 2)")


def run_scene(
    name: str, steps: int, skip_weightfree: bool, skip_timing: bool, only_weightfree: bool, refine_min_gain: float,
    compare_every_ray: bool,
) -> None:
    scene_args = dict(SCENES[name])
    species = scene_args.pop("species")
    data = scene(species, **scene_args)
    classes, _, _ = load_truth_meta(data)
    print(f"\n{name}: {data.name}")
    if not only_weightfree:
        everything = prompts_for_all_instances(data, classes)
        prompts_path = data / "all-instances-prompts.json"
        save_prompts(prompts_path, everything)
        pipeline, _ = trained_pipeline(species, steps=steps, masks_prompts=prompts_path, **scene_args)
        run_ground_truth_masks(pipeline, data, everything, skip_timing, refine_min_gain, compare_every_ray)
    if not skip_weightfree:
        pipeline, _ = trained_pipeline(species, steps=steps, **scene_args)
        run_weightfree(pipeline, data, species, {"width": scene_args["width"], "height": scene_args["height"]})


def run_ground_truth_masks(
    pipeline: IPENSPipeline, data: Path, everything: PromptSet, skip_timing: bool, refine_min_gain: float = 0.0,
    compare_every_ray: bool = False,
) -> None:
    """The masks segmenter fed ground-truth masks of every instance (`everything`, the prompts the field was
    trained with, as `ns-train --pipeline.segmenter masks` trains), then (unless skipped) the speed figures."""
    pipeline.config.segmenter = "masks"
    pipeline.config.masks_dir = data / "gt" / "masks"
    pipeline.segment_and_lift(everything)
    goals = {"leaf": 0.85, "stem": 0.85, "panicle": 0.85, "grain": 0.60}
    print_scores("masks segmenter fed ground-truth masks, export without depth refinement",
                 scores_3d(pipeline, data, refinement=None), goals)
    print_scores("masks segmenter fed ground-truth masks", scores_3d(pipeline, data), goals)
    if refine_min_gain:
        print_scores(f"masks segmenter fed ground-truth masks, export with --refine-min-gain {refine_min_gain:g}",
                     scores_3d(pipeline, data, DepthRefinement.in_cm(per_cm=1.0, min_gain=refine_min_gain)), goals)
    if compare_every_ray:
        print_every_ray_comparison(pipeline, data, everything, goals)
    if not skip_timing:
        print_timings(pipeline, everything)


def print_every_ray_comparison(pipeline: IPENSPipeline, data: Path, everything: PromptSet, goals: Dict[str, float]) -> None:
    """Lifting time with the far rays subsampled (the default) and with every ray rendered, then the export
    without refinement from the every-ray grid, beside the subsampled grid's row above (same field, same masks)."""
    lifting = pipeline.config.lifting
    stride = lifting.far_ray_stride
    subsampled = timed_lift(pipeline, everything, "linear")
    lifting.far_ray_stride = 1
    every = timed_lift(pipeline, everything, "linear")
    print(f"  lifting {len(everything.targets)} targets: far rays 1 in {stride}x{stride} {subsampled:.1f} s, "
          f"every ray {every:.1f} s -> {every / subsampled:.2f}x")
    print_scores("as the first row, lifted from every ray (--pipeline.lifting.far-ray-stride 1)",
                 scores_3d(pipeline, data, refinement=None), goals)
    lifting.far_ray_stride = stride


def run_weightfree(pipeline: IPENSPipeline, data: Path, species: str, size: Dict[str, int]) -> None:
    """The weight-free segmenter from the scene's recorded prompts, lifted and exported."""
    frames_meta = json.loads((data / "transforms.json").read_text())["frames"]
    sizes = [(size["width"], size["height"])] * len(frames_meta)
    prompts = load_prompts(data / "prompts.json", [f["file_path"] for f in frames_meta], sizes)
    pipeline.config.segmenter = "weightfree"
    pipeline.config.lifting.method = "linear"
    start = time.perf_counter()
    pipeline.segment_and_lift(prompts)
    per_class = scores_3d(pipeline, data)
    wanted = PAPER_CLASSES[species]
    miou = float(np.mean([per_class[c]["iou"] for c in wanted if c in per_class]))
    goal = 0.64 if species == "rice" else 0.90
    print_scores(f"weight-free segmenter from the recorded prompts ({time.perf_counter() - start:.0f} s)", per_class, {})
    print(f"  mIoU over {', '.join(wanted)}: {miou:.3f} (target >= {goal:.2f}: {'met' if miou >= goal else 'MISSED'})")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--steps", type=int, default=3000)
    parser.add_argument("--scenes", nargs="+", default=list(SCENES), choices=list(SCENES))
    group = parser.add_mutually_exclusive_group()
    group.add_argument("--skip-weightfree", action="store_true")
    group.add_argument("--only-weightfree", action="store_true", help="skip the ground-truth-mask rows and the timings")
    parser.add_argument("--skip-timing", action="store_true", help="accuracy only (the timings do not depend on it)")
    parser.add_argument("--refine-min-gain", type=float, default=0.0,
                        help="also score the ground-truth-mask export refined with this min_gain (0: no extra row)")
    parser.add_argument("--compare-every-ray", action="store_true",
                        help="also lift from every ray (no far-ray subsampling): both lifting times, and its export")
    args = parser.parse_args()
    for name in args.scenes:
        run_scene(name, args.steps, args.skip_weightfree, args.skip_timing, args.only_weightfree, args.refine_min_gain,
                  args.compare_every_ray)


if __name__ == "__main__":
    main()

"""2D mask quality and speed of the segmenters on generated scenes with their recorded prompts.

For each segmenter that can run here, on generated rice and wheat scenes (ipens-synth) with
the clicks of their own prompts.json (2 positive + 2 negative per visible target on frames 0
and F // 2), prints per class (leaf, stem, panicle, grain):
- the mean per-frame mask IoU over every (prompted target, frame) pair where the target has
  >= 1 ground-truth pixel, and the same over pairs with >= 20 px, next to the issue-3 targets
  (>= 0.70 leaves, stems, panicles; >= 0.40 grains);
- the time per frame of the segmenter (for `weightfree` that includes rendering every
  frame through the field).
Rows: `weightfree` (raw masks and after the default residual handling, 5x5 close-open),
`masks` fed the ground-truth masks (a sanity row, must be 1.0), `sam2` only when a
checkpoint is found. Targets that got no prompt cannot be segmented and are not counted
(their number is printed).

Rice grains are 1-2 px at 320x240, so rice runs at 640x480 by default; wheat at 320x240.
The fields are ipens-lite, trained with nerfstudio's Trainer on first use
(benchmarks/trained_scene.py, minutes per scene on 2 cores), then loaded.
The weight-free settings were tuned on seed 1; report on other seeds.

    .venv/bin/python benchmarks/bench_segmenters.py [--seeds 0 2] [--species rice wheat] [--steps 3000]
        [--render-stride 1] [--size rice=640x480] [--picture]
    .venv/bin/python benchmarks/bench_segmenters.py --oracle ...   # weight-free steps on ray-cast depth, no field
    .venv/bin/python benchmarks/bench_segmenters.py --field-ceiling ...   # best any field-carried mask can do

`--field-ceiling` bounds every segmenter that decides pixels through the field: the
ground-truth masks of every instance are lifted into the grid (the `masks` segmenter,
`bench_lifting.py`'s 3D rows), and the grid is rendered back into every frame through
the field's own weights. Its per-frame IoU is what a perfect 3D labelling scores once the
field's rendering of thin organs decides the pixels; a second row keeps exactly the true
foreground pixels and gives each the nearest rendered label (perfect boundaries, the
field's identities).
"""

from __future__ import annotations

import argparse
import json
import time
from collections import defaultdict
from pathlib import Path
from typing import Dict, List, Optional, Tuple

import numpy as np

from ipens_plugin.compat import flush_denormals  # noqa: E402

flush_denormals()  # before torch's first parallel operation (renders slow down ~10x otherwise)
from trained_scene import scene, trained_pipeline  # noqa: E402
from bench_lifting import prompts_for_all_instances  # noqa: E402

from ipens_plugin.evaluation.evaluate import load_truth_meta  # noqa: E402

from ipens_plugin.surface.frame_surface import FrameSurface  # noqa: E402
from ipens_plugin.lifting.lift import assign_instances  # noqa: E402

from ipens_plugin.formats.prompts import PromptSet, load_prompts  # noqa: E402
from ipens_plugin.segmenters.residual import DEFAULT_KERNEL_SIZE, ResidualConfig  # noqa: E402
from ipens_plugin.segmenters.base import FrameLabels  # noqa: E402
from ipens_plugin.segmenters.frames import DatasetFrameSource  # noqa: E402
from ipens_plugin.formats.label_images import read_label_png  # noqa: E402
from ipens_plugin.segmenters.masks import PrecomputedMasksSegmenter  # noqa: E402
from ipens_plugin.segmenters.weightfree.growth import WeightFreeConfig, segment_surfaces  # noqa: E402
from ipens_plugin.segmenters.weightfree.segmenter import WeightFreeSegmenter  # noqa: E402

CLASSES = ("leaf", "stem", "panicle", "grain")
TARGETS = {"leaf": 0.70, "stem": 0.70, "panicle": 0.70, "grain": 0.40}
SIZES = {"rice": (640, 480), "wheat": (320, 240)}
MIN_PX = 20


def gt_masks(data: Path, n_frames: int, file_paths: List[str]) -> List[np.ndarray]:
    return [read_label_png(data / "gt" / "masks" / f"{Path(file_paths[i]).stem}.png") for i in range(n_frames)]


def scene_inputs(data: Path) -> Tuple[DatasetFrameSource, PromptSet, List[np.ndarray]]:
    """A generated scene's frames, its recorded prompts and its ground-truth label images."""
    source = DatasetFrameSource(data)
    dataset = source.dataset
    prompts = load_prompts(data / "prompts.json", dataset.file_paths, dataset.sizes_wh)
    return source, prompts, gt_masks(data, len(dataset), dataset.file_paths)


def per_frame_ious(labels: FrameLabels, gt: List[np.ndarray], prompts: PromptSet) -> Dict[str, List[Tuple[float, int]]]:
    """class -> [(IoU, GT pixels)] for every prompted target on every frame where it is visible."""
    out: Dict[str, List[Tuple[float, int]]] = defaultdict(list)
    for i, truth in enumerate(gt):
        pred = labels.get(i)
        for target in prompts.targets:
            t = truth == target.id
            n = int(t.sum())
            if n == 0:
                continue
            p = pred == target.id if pred is not None else np.zeros_like(t)
            out[target.label.lower()].append((float((t & p).sum()) / float((t | p).sum()), n))
    return out


def summary(ious: Dict[str, List[Tuple[float, int]]], cls: str) -> Tuple[float, float, int]:
    pairs = ious.get(cls, [])
    all_ = [v for v, _ in pairs]
    big = [v for v, n in pairs if n >= MIN_PX]
    return (float(np.mean(all_)) if all_ else float("nan"), float(np.mean(big)) if big else float("nan"), len(all_))


def print_rows(title: str, rows: List[Tuple[str, Dict[str, List[Tuple[float, int]]], float]]) -> None:
    print(f"\n== {title}")
    header = f"{'segmenter':<22}" + "".join(f"{c + ' (>=20px)':>27}" for c in CLASSES) + f"{'s/frame':>9}"
    print(header)
    print(f"{'target':<22}" + "".join(f"{'>= %.2f' % TARGETS[c]:>27}" for c in CLASSES))
    for name, ious, per_frame in rows:
        cells = []
        for c in CLASSES:
            mean_all, mean_big, n = summary(ious, c)
            mark = "" if np.isnan(mean_all) else (" ok" if mean_all >= TARGETS[c] else " MISS")
            cells.append(f"{mean_all:.3f} ({mean_big:.3f}) n={n}{mark}")
        print(f"{name:<22}" + "".join(f"{cell:>27}" for cell in cells) + f"{per_frame:>9.2f}")


def find_sam2() -> Optional[str]:
    """None when SAM2 can run here, else why not."""
    try:
        from ipens_plugin.segmenters.sam2 import DEFAULT_CONFIG, find_checkpoint  # type: ignore[attr-defined]
    except ImportError as error:
        return f"sam2 segmenter not importable ({error})"
    try:
        find_checkpoint(DEFAULT_CONFIG, None)
    except Exception as error:  # the message says where the checkpoint goes
        return str(error).splitlines()[0]
    return None


def run_scene(species: str, seed: int, frames: int, sam2_reason: Optional[str], steps: int, render_stride: int):
    width, height = SIZES[species]
    pipeline, data = trained_pipeline(species, steps=steps, seed=seed, frames=frames, width=width, height=height)
    source, prompts, gt = scene_inputs(data)
    dataset = source.dataset
    instances = json.loads((data / "gt" / "instances.json").read_text())["instances"]
    visible = {int(k) for m in gt for k in np.unique(m) if k}
    prompted = set(prompts.ids)
    missing = defaultdict(int)
    for inst in instances:
        if inst["id"] in visible and inst["id"] not in prompted:
            missing[inst["class"]] += 1

    rows = []
    segmenter = WeightFreeSegmenter(pipeline.views, render_stride=render_stride)
    start = time.perf_counter()
    labels = segmenter.segment(source, prompts)
    per_frame = (time.perf_counter() - start) / len(dataset)
    rows.append(("weightfree", per_frame_ious(labels, gt, prompts), per_frame))
    residual = ResidualConfig(kernel_size=DEFAULT_KERNEL_SIZE)
    start = time.perf_counter()
    cleaned = residual.apply_all(labels)
    rows.append(("weightfree+residual", per_frame_ious(cleaned, gt, prompts), per_frame + (time.perf_counter() - start) / len(dataset)))
    masks = PrecomputedMasksSegmenter(data / "gt" / "masks", unknown_ids="drop")
    start = time.perf_counter()
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        gt_labels = masks.segment(source, prompts)
    rows.append(("masks (GT, sanity)", per_frame_ious(gt_labels, gt, prompts), (time.perf_counter() - start) / len(dataset)))
    if sam2_reason is None:
        from ipens_plugin.segmenters.sam2 import SAM2Segmenter

        sam2 = SAM2Segmenter()
        start = time.perf_counter()
        sam_labels = sam2.segment(source, prompts)
        rows.append(("sam2", per_frame_ious(sam_labels, gt, prompts), (time.perf_counter() - start) / len(dataset)))
    title = f"{species} seed {seed}, {len(dataset)} frames at {width}x{height}, field {steps} steps, render stride {render_stride}"
    if missing:
        title += "; visible but never prompted (not counted): " + ", ".join(f"{v} {k}" for k, v in sorted(missing.items()))
    print_rows(title, rows)
    return labels, gt, source, prompts, rows


def oracle_surfaces(species: str, seed: int, frames: int, width: int, height: int) -> List[FrameSurface]:
    """Per-pixel surface points ray-cast from the generator's own meshes: what a perfect field would give.

    A diagnostic of the segmenter's steps 2-6 apart from the field; the segmenter itself
    never sees this (it gets FrameSurfaces, as from any field).
    """
    from ipens_plugin.synth.generate import build_scene

    _, renderer, camera, poses = build_scene(species, seed, frames, width, height)
    jj, ii = np.meshgrid(np.arange(height, dtype=np.float64), np.arange(width, dtype=np.float64), indexing="ij")
    out = []
    for c2w in poses:
        hits, dirs = renderer._cast_pixels(ii + 0.5, jj + 0.5, c2w, camera)
        t = hits["t_hit"].astype(np.float64)
        ok = np.isfinite(t)
        points = np.where(ok[:, None], c2w[:3, 3] + dirs * np.where(ok, t, 0.0)[:, None], np.nan).reshape(height, width, 3)
        z_depth = np.where(ok, t * (dirs @ -c2w[:3, 2]), np.inf).reshape(height, width)
        out.append(FrameSurface(points.astype(np.float32), z_depth.astype(np.float32), np.zeros((height, width, 3), np.uint8),
                                ok.reshape(height, width).astype(np.float32), 1))
    return out


def run_oracle(species: str, seed: int, frames: int, config: WeightFreeConfig) -> None:
    width, height = SIZES[species]
    data = scene(species, seed=seed, frames=frames, width=width, height=height)
    source, prompts, gt = scene_inputs(data)
    dataset = source.dataset
    surfaces = oracle_surfaces(species, seed, frames, width, height)
    images = [source.image(i) for i in range(len(dataset))]
    start = time.perf_counter()
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # oracle surfaces carry no rendered colour
        labels = segment_surfaces(surfaces, images, prompts, config, 1.0)
    per_frame = (time.perf_counter() - start) / len(dataset)
    print_rows(f"{species} seed {seed}, {len(dataset)} frames at {width}x{height}, ORACLE depth (ray-cast meshes, no field)",
               [("weightfree steps 2-6", per_frame_ious(labels, gt, prompts), per_frame)])


def rendered_grid_labels(pipeline, frame_index: int, min_opacity: float) -> np.ndarray:
    """[H, W] target ids of the lifted grid rendered into one frame (0 where no score passes or the
    field puts less than `min_opacity` inside the plant's box)."""
    model = pipeline.model
    _, outputs = pipeline.views.frame_outputs(frame_index, box_training=model.object_aabb, masks=True)
    scores = outputs["ipens_masks"]
    channel, _ = assign_instances(scores.reshape(-1, scores.shape[-1]), pipeline.config.model.mask_score_threshold)
    ids = np.array([0] + list(model.mask_grid.target_ids))
    opaque = (outputs["box_accumulation"][..., 0] >= min_opacity).cpu().numpy()
    return np.where(opaque, ids[channel.cpu().numpy().reshape(opaque.shape)], 0)


def nearest_label_within(labels: np.ndarray, foreground: np.ndarray) -> np.ndarray:
    """Each foreground pixel takes the label of the nearest labelled pixel; the rest get 0."""
    from scipy.ndimage import distance_transform_edt

    if not (labels > 0).any():
        return np.zeros_like(labels)
    _, (rows, cols) = distance_transform_edt(labels == 0, return_indices=True)
    return np.where(foreground, labels[rows, cols], 0)


def run_field_ceiling(species: str, seed: int, frames: int, steps: int) -> None:
    width, height = SIZES[species]
    pipeline, data = trained_pipeline(species, steps=steps, seed=seed, frames=frames, width=width, height=height)
    source, prompts, gt = scene_inputs(data)
    dataset = source.dataset
    classes, _, _ = load_truth_meta(data)
    pipeline.config.segmenter = "masks"
    pipeline.config.masks_dir = data / "gt" / "masks"
    pipeline.config.lifting.method = "linear"
    pipeline.segment_and_lift(prompts_for_all_instances(data, classes))
    start = time.perf_counter()
    rendered = {i: rendered_grid_labels(pipeline, i, WeightFreeConfig().min_opacity) for i in range(len(dataset))}
    per_frame = (time.perf_counter() - start) / len(dataset)
    ids = prompts.ids
    snapped = {i: nearest_label_within(rendered[i], np.isin(gt[i], ids)) for i in rendered}
    print_rows(
        f"{species} seed {seed}, {len(dataset)} frames at {width}x{height}, field {steps} steps: ground-truth masks "
        "lifted, then rendered back through the field (a ceiling, not a segmenter)",
        [("GT grid rendered", per_frame_ious(rendered, gt, prompts), per_frame),
         ("+ true foreground", per_frame_ious(snapped, gt, prompts), per_frame)],
    )


def picture(path: Path, scenes) -> None:
    """A few frames of each scene: photo, weight-free masks over it, ground truth over it."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ipens_plugin.formats.palette import instance_colour

    def overlay(image: np.ndarray, label: np.ndarray, ids: List[int]) -> np.ndarray:
        out = image.astype(np.float32).copy()
        for tid in ids:
            where = label == tid
            out[where] = 0.35 * out[where] + 0.65 * np.array(instance_colour(tid), np.float32)
        return out.clip(0, 255).astype(np.uint8)

    rows = []
    for name, labels, gt, source, prompts in scenes:
        n = len(source)
        for i in (0, n // 4, n // 2):
            ids = prompts.ids
            truth = np.where(np.isin(gt[i], ids), gt[i], 0)
            rows.append((f"{name} frame {i}", source.image(i), labels[i], truth, ids))
    fig, axes = plt.subplots(len(rows), 3, figsize=(12, 3.2 * len(rows)))
    for r, (title, image, pred, truth, ids) in enumerate(rows):
        for c, (panel, sub) in enumerate(((image, "photo"), (overlay(image, pred, ids), "weight-free"), (overlay(image, truth, ids), "ground truth"))):
            axes[r, c].imshow(panel, interpolation="nearest")
            axes[r, c].set_title(f"{title}: {sub}", fontsize=9)
            axes[r, c].axis("off")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    print(f"\nwrote {path}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 2])
    parser.add_argument("--species", nargs="+", default=["rice", "wheat"])
    parser.add_argument("--frames", type=int, default=48)
    parser.add_argument("--steps", type=int, default=3000, help="training steps of each scene's ipens-lite field")
    parser.add_argument("--render-stride", type=int, default=1, help="weight-free: render every n-th pixel")
    parser.add_argument("--size", action="append", default=[], metavar="SPECIES=WxH", help="e.g. rice=320x240")
    parser.add_argument("--picture", action="store_true", help="write docs/images/masks_over_frames.png")
    parser.add_argument("--oracle", action="store_true", help="only the weight-free steps on ray-cast (perfect) depth, no field")
    parser.add_argument("--field-ceiling", action="store_true", help="only the ground-truth grid rendered back through the field")
    args = parser.parse_args()
    for item in args.size:
        species, size = item.split("=")
        width, height = size.lower().split("x")
        SIZES[species] = (int(width), int(height))
    if args.oracle:
        for species in args.species:
            for seed in args.seeds:
                run_oracle(species, seed, args.frames, WeightFreeConfig())
        return
    if args.field_ceiling:
        for species in args.species:
            for seed in args.seeds:
                run_field_ceiling(species, seed, args.frames, args.steps)
        return
    sam2_reason = find_sam2()
    if sam2_reason:
        print(f"sam2: skipped ({sam2_reason})")
    scenes = []
    for species in args.species:
        for seed in args.seeds:
            labels, gt, source, prompts, _ = run_scene(species, seed, args.frames, sam2_reason, args.steps, args.render_stride)
            scenes.append((f"{species} s{seed}", labels, gt, source, prompts))
    if args.picture:
        picture(Path(__file__).resolve().parents[1] / "docs" / "images" / "masks_over_frames.png", scenes[:: max(1, len(args.seeds))])


if __name__ == "__main__":
    main()

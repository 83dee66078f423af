"""Per-instance points from the trained model: every opaque pixel's surface point, labelled by the grid.

Each frame is rendered; a pixel whose ray is opaque gives its median-depth surface point
(dataset frame and units) and its rendered colour. Points outside the mask grid's box are
left out (walls, floor). By default each point is then slid along its ray to where the
photos of neighbouring frames agree best (`surface/refine.py`): the field's depth of
dark, weakly textured surfaces is centimetres off, the photos' is not. Only points that a
target could claim after moving are refined (`MaskGrid.claimable`); pot, soil and the rest
stay where they were rendered, as background. A point's instance
is the target whose grid score at the point itself (trilinear) is highest and above the
threshold; that score is exported with it. The score at the point, not the ray's
weight-averaged M(r): a refined point may have left the blur of weights it came from
(onto the background behind a thin leaf, say), and its label must follow it. Where the
masks the grid was lifted from are at hand (`ViewMasks`), the score at a point that some
masked frame sees is instead counted from the masks of the frames that see it, among the
targets the grid lets reach it (`view_votes.py`: grid cells are coarser than a grain).
One point is kept per `dedupe_voxel` cell.

A prompted target that ends with no points, or with far fewer than its masks imply, is
never silent: the export warns (`SparseTargetWarning`), writes a `note` for it into
instances.json (docs/formats.md §4) and counts it in its summary line.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Dict, List, Optional, Sequence

import numpy as np
import torch
from tqdm import tqdm

from ipens_plugin.formats.instances import write_instances
from ipens_plugin.geometry.frames import dataset_to_training_points
from ipens_plugin.geometry.units import units_per_cm
from ipens_plugin.lifting.grid import MaskGrid
from ipens_plugin.lifting.lift import assign_instances
from ipens_plugin.surface.refine import REFINE_SEARCH_CM, REFINE_STEP_CM, REFINE_VIEWS, DepthRefinement
from ipens_plugin.surface.view_votes import VISIBLE_WITHIN_CM, ViewMasks, view_vote_scores
from ipens_plugin.surface.views import FieldViews

DEDUPE_CM = 0.05
"""One exported point per cell of this edge (cm): frames see the same surface many times."""
GRID_FLOOR_MARGIN = 1e-3
"""A grid score this far above its floor -lambda means some ray of the target voted near the point (float16 scores)."""
FEW_POINTS_FRACTION = 0.1
"""A target has few points when its points per masked surface pixel fall below this fraction of the median
target's: organs of any size keep roughly the same ratio, one the lifting or the box lost does not."""


class SparseTargetWarning(UserWarning):
    """A prompted target exported with no points, or with far fewer than its masks imply."""


@dataclass
class ExportSettings:
    """How densely the export samples the views and how it refines the points (`ns-export ipens-*` flags)."""

    stride: int = 2
    """Render every stride-th pixel of each frame (1 = every pixel)."""
    min_opacity: float = 0.9
    """Only pixels whose rendered opacity reaches this become points."""
    score_threshold: float = 0.0
    """A point belongs to the best-scoring target only if that score exceeds this."""
    refine_depth: bool = True
    """Slide each point along its ray to where the photos of neighbouring frames agree (docs/how-it-works.md)."""
    refine_search_cm: float = REFINE_SEARCH_CM
    """How far in front of and behind the rendered depth to search, in cm."""
    refine_step_cm: float = REFINE_STEP_CM
    """Spacing of the searched depths, in cm."""
    refine_views: int = REFINE_VIEWS
    """Neighbouring frames (within 60 degrees of viewing direction) each point is compared with."""
    refine_min_gain: float = 0.0
    """A point moves only where the photos agree at least this fraction better than at its rendered depth;
    0.3 suits fields trained 10000 steps or more, whose organ depths are already right (docs/how-it-works.md)."""

    def refinement(self, per_cm: float) -> Optional[DepthRefinement]:
        """The depth refinement these settings ask for, in the units of a dataset with `per_cm` units per cm."""
        if not self.refine_depth:
            return None
        return DepthRefinement.in_cm(per_cm, self.refine_search_cm, self.refine_step_cm, self.refine_views,
                                     self.refine_min_gain)

@dataclass
class SurfacePoints:
    """Opaque surface points inside a box, from every rendered frame, dataset frame and units."""

    points: List[np.ndarray]
    """Per frame, [M, 3] float64."""
    colours: List[np.ndarray]
    """Per frame, [M, 3] uint8 rendered colour."""
    pixels: List[np.ndarray]
    """Per frame, [M] int64 flat index of each point's pixel in the stride render (the refinement cache's key)."""
    occluder_z_depth: List[np.ndarray]
    """Per frame, [H / stride, W / stride] rendered z-depth where the render is opaque, inf elsewhere."""
    stride: int


@dataclass
class InstancePoints:
    """Exported points, dataset frame and units."""

    points: np.ndarray
    """[P, 3] float32."""
    colours: np.ndarray
    """[P, 3] uint8 rendered colour."""
    instance: np.ndarray
    """[P] int32 target id, 0 for none."""
    score: np.ndarray
    """[P] float32 mask score of the chosen (or best) target."""
    target_ids: List[int] = field(default_factory=list)
    """Every target of the grid, with points or not."""
    notes: Dict[int, str] = field(default_factory=dict)
    """Target id -> why it has no or few points (`sparse_target_notes`); only such targets are listed."""

    def summary(self) -> str:
        """One line for the end of an export: points, targets, and how many came out empty or sparse."""
        empty = sum(1 for note in self.notes.values() if note.startswith("no points"))
        line = (f"{len(self.points)} points, {int((self.instance > 0).sum())} of them in {len(self.target_ids)} targets; "
                f"targets with no points: {empty}, with few points: {len(self.notes) - empty}")
        return line + (" (see their note in instances.json)" if self.notes else "")


def collect_surface_points(
    views: FieldViews,
    aabb_training: torch.Tensor,
    stride: int = 2,
    min_opacity: float = 0.9,
) -> SurfacePoints:
    """Render every frame every `stride` pixels; keep opaque points inside `aabb_training` [2, 3] (training frame)."""
    out = SurfacePoints(points=[], colours=[], pixels=[], occluder_z_depth=[], stride=stride)
    for index in tqdm(range(len(views)), desc="export: rendering frames"):
        surface = views.render(index, stride=stride)
        out.occluder_z_depth.append(surface.occluder_z_depth())
        keep = (surface.accumulation >= min_opacity) & np.isfinite(surface.points_dataset).all(axis=-1)
        keep &= views.in_box(surface.points_dataset, aabb_training)
        out.points.append(surface.points_dataset[keep].astype(np.float64))
        out.colours.append(surface.rgb[keep])
        out.pixels.append(np.flatnonzero(keep))
    return out


def refine_surface_points(
    views: FieldViews, surface: SurfacePoints, refinement: DepthRefinement, aabb_training: torch.Tensor,
    picked: Optional[List[np.ndarray]] = None,
) -> SurfacePoints:
    """`surface` with every frame's points slid along their rays to where the photos agree; points
    that this moves out of `aabb_training` [2, 3] are dropped, as if they had been rendered there.

    With `picked` (per frame, [M] bool over its points), only the picked points are refined; the
    others stay where they were rendered."""
    if picked is None:
        picked = [np.ones(len(points), bool) for points in surface.points]
    refined = views.refine_points([points[pick] for points, pick in zip(surface.points, picked)],
                                  [pixels[pick] for pixels, pick in zip(surface.pixels, picked)],
                                  surface.occluder_z_depth, surface.stride, refinement)
    points, colours, pixels = [], [], []
    for frame_points, frame_colours, frame_pixels, pick, moved in zip(surface.points, surface.colours, surface.pixels,
                                                                      picked, refined):
        frame_points = frame_points.copy()
        frame_points[pick] = moved
        keep = ~pick | views.in_box(frame_points, aabb_training)
        points.append(frame_points[keep])
        colours.append(frame_colours[keep])
        pixels.append(frame_pixels[keep])
    return replace(surface, points=points, colours=colours, pixels=pixels)


def collect_instance_points(
    views: FieldViews,
    grid: MaskGrid,
    stride: int = 2,
    min_opacity: float = 0.9,
    score_threshold: float = 0.0,
    dedupe_voxel: float = 0.05,
    refinement: Optional[DepthRefinement] = None,
    view_masks: Optional[ViewMasks] = None,
) -> InstancePoints:
    """Surface points of every frame inside the grid's box, labelled with the grid, or with `view_masks` by the
    views that see them (`point_scores`); one per `dedupe_voxel` cell."""
    if grid.is_empty:
        raise ValueError("export: the model's mask grid is empty; run lifting first (ns-train with --pipeline.prompts)")
    target_ids = np.asarray([0] + grid.target_ids, dtype=np.int32)
    surface = collect_surface_points(views, grid.aabb, stride, min_opacity)
    if refinement is not None:
        stacked = np.concatenate(surface.points)
        training = dataset_to_training_points(torch.from_numpy(stacked), views.transform_3x4, views.scale)
        reach_training = refinement.search * views.scale
        claimable = grid.claimable(training.float().to(grid.aabb.device), reach_training, score_threshold).cpu().numpy()
        picked = np.split(claimable, np.cumsum([len(points) for points in surface.points])[:-1])
        surface = refine_surface_points(views, surface, refinement, grid.aabb, picked)
    all_points = np.concatenate(surface.points)
    scores = point_scores(views, grid, all_points, surface, view_masks)
    channel, best = assign_instances(torch.from_numpy(scores), score_threshold)
    keys = np.floor(all_points / dedupe_voxel).astype(np.int64)
    _, keep = np.unique(keys, axis=0, return_index=True)
    keep.sort()
    return InstancePoints(
        points=all_points[keep].astype(np.float32),
        colours=np.concatenate(surface.colours)[keep],
        instance=target_ids[channel.numpy()][keep].astype(np.int32),
        score=best.numpy().astype(np.float32)[keep],
        target_ids=list(grid.target_ids),
    )


def point_scores(
    views: FieldViews, grid: MaskGrid, points: np.ndarray, surface: SurfacePoints, view_masks: Optional[ViewMasks]
) -> np.ndarray:
    """[P, N] score of every target at dataset-frame `points`: the grid's, or with `view_masks` the views' vote
    (`view_votes.py`) at points some masked frame sees, for the targets whose grid score there is above its
    floor -lambda (a ray of theirs reached the point's cell); others keep -lambda."""
    training = dataset_to_training_points(torch.from_numpy(points), views.transform_3x4, views.scale)
    grid_scores = grid.query(training.float().to(grid.aabb.device)).float().cpu().numpy()
    if view_masks is None:
        return grid_scores
    per_cm, _ = units_per_cm(views.frames.units)
    lambdas = np.asarray(view_masks.lambdas, np.float32)
    voted, seen = view_vote_scores(points, views.frames.c2w, views.frames.intrinsics, view_masks.frame_channels,
                                   surface.occluder_z_depth, surface.stride, lambdas, VISIBLE_WITHIN_CM * per_cm)
    reachable = grid_scores > -lambdas + GRID_FLOOR_MARGIN
    scores = np.where(reachable, voted, -lambdas)
    return np.where(seen[:, None] > 0, scores, grid_scores)


def sparse_target_notes(
    target_ids: Sequence[int],
    n_points: Sequence[int],
    surface_pixels: Sequence[int],
    max_scores: Sequence[float],
    score_threshold: float = 0.0,
) -> Dict[int, str]:
    """Target id -> note, for each target exported with no points or with few (`FEW_POINTS_FRACTION`).

    `n_points` are the exported points per target; `surface_pixels` the opaque masked pixels each target
    had when it was lifted (`MaskGrid.surface_pixels`, may be empty for older grids); `max_scores` each
    target's highest grid score. The note says where the target was lost, as far as these tell.
    """
    known = len(surface_pixels) == len(target_ids)
    ratios = [n / s for n, s in zip(n_points, surface_pixels) if s > 0] if known else []
    typical = float(np.median(ratios)) if ratios else 0.0
    notes: Dict[int, str] = {}
    for k, tid in enumerate(target_ids):
        masked = surface_pixels[k] if known else None
        if n_points[k] == 0:
            if masked == 0:
                why = "its masks mark no surface that the field makes opaque (empty masks, or an organ the field did not reconstruct)"
            elif max_scores[k] <= score_threshold:
                why = (f"lifting gave it no voxel (highest score {max_scores[k]:.2f}): most views through its voxels "
                       "say another target or none; a lower lambda for its class keeps more")
            else:
                why = "no opaque surface point of the exported frames falls in its voxels"
            notes[int(tid)] = f"no points: {why}"
        elif masked and typical > 0 and n_points[k] / masked < FEW_POINTS_FRACTION * typical:
            notes[int(tid)] = (f"few points: {n_points[k]} for {masked} masked surface pixels, where the median "
                               f"target has {typical:.2f} points per pixel")
    return notes


def export_instances(
    views: FieldViews, grid: MaskGrid, settings: ExportSettings, out_dir: Path, overwrite: bool = False,
    view_masks: Optional[ViewMasks] = None,
) -> InstancePoints:
    """Collect the labelled points of a lifted model and write them as an instance export (docs/formats.md §4);
    with `view_masks` (`IPENSPipeline.view_masks`) points are labelled by the views that see them.

    The one export path: `ns-export ipens-instances`, `ipens-traits` and the viewer's Export button call it.
    """
    per_cm, _ = units_per_cm(views.frames.units)
    instances = collect_instance_points(
        views,
        grid,
        stride=settings.stride,
        min_opacity=settings.min_opacity,
        score_threshold=settings.score_threshold,
        dedupe_voxel=DEDUPE_CM * per_cm,
        refinement=settings.refinement(per_cm),
        view_masks=view_masks,
    )
    n_points = [int((instances.instance == tid).sum()) for tid in grid.target_ids]
    max_scores = grid.scores.float().amax(dim=(1, 2, 3)).cpu().tolist()
    instances.notes = sparse_target_notes(grid.target_ids, n_points, grid.surface_pixels, max_scores,
                                          settings.score_threshold)
    for tid, label in zip(grid.target_ids, grid.labels):
        if tid in instances.notes:
            warnings.warn(f"export: target {tid} ({label}): {instances.notes[tid]}", SparseTargetWarning, stacklevel=2)
    targets = [{"id": i, "label": label, **({"note": instances.notes[i]} if i in instances.notes else {})}
               for i, label in zip(grid.target_ids, grid.labels)]
    write_instances(out_dir, instances.points, instances.colours, instances.instance, instances.score, targets,
                    views.frames.units, overwrite=overwrite)
    return instances

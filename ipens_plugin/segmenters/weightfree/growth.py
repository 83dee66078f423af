"""A segmenter that needs no learned weights: clicks grow over the radiance field's surface.

SAM2 carries masks through a video with a learned memory. Here the trained radiance
field plays that role: it knows the 3D surface behind every pixel of every frame.

1. Surface: every frame is rendered once, counting only what the field puts inside the
   plant's box (`surface/box_depth.py`: a thin organ in front of the booth gets its own depth, not
   the wall's); each pixel's median-depth point (dataset frame), slid along its ray to where
   the photos agree (`surface/refine.py`), joins a surface cloud, voxel-averaged, with the
   photo's colour, when its in-box opacity reaches `min_cloud_opacity`.
2. Seeds: each click of each target is lifted to the surface point under it.
3. Growth: all targets grow at once over a k-nearest-neighbour graph of the surface by
   multi-source Dijkstra; an edge costs its length times exp(colour_weight * colour step),
   and edges whose colour step exceeds `max_colour_step` are cut, so fronts cross colour
   edges (grain to branch, leaf to wall) reluctantly or not at all. Edges into a colour
   that no positive click shows cost more again (exp(click_colour_weight * distance to the
   nearest click colour)), so a leaf's front does not flood the pot or the soil. Every surface point
   goes to the target whose seeds reach it cheapest, within that target's cost limit
   (`max_cost_cm`, or the class's entry of `class_max_cost_cm`).
4. Negative clicks: a negative click of target A that A's front reached becomes a
   background seed and the growth is run again, until no negative click is claimed by its
   own target (at most `negative_rounds` times) — "not this target" is kept exactly,
   while a negative click lying on another target leaves that target alone.
5. Carry: each frame's label image is the label of the surface point under each pixel
   (nearest cloud point within tolerance), so occlusion is handled by the field's depth.
6. Refinement (optional): pixels near a label boundary may move to a label of their
   window whose per-frame colour model explains their photo colour clearly better, which
   puts boundaries on the image's own edges where depth and voxels are coarser than a pixel.

Steps 1-6 are plain functions on arrays (tested in tests/test_weightfree.py);
`segmenter.py` renders the frames and calls them.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from typing import Dict, List, Sequence, Tuple

import numpy as np
from scipy import ndimage
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra
from scipy.spatial import cKDTree

from ipens_plugin.formats.prompts import FramePrompt, PromptSet
from ipens_plugin.geometry.voxels import voxel_average
from ipens_plugin.runtime import ieee_floats
from ipens_plugin.segmenters.base import FrameLabels
from ipens_plugin.surface.frame_surface import FrameSurface

BACKGROUND = 0


@dataclass(frozen=True)
class WeightFreeConfig:
    """Sizes are in centimetres and converted with the dataset's units; pixel sizes in original pixels."""

    voxel_cm: float = 0.2
    """Voxel edge of the surface cloud (cm)."""
    neighbours: int = 10
    """k of the surface graph."""
    max_edge_voxels: float = 3.0
    """Graph edges longer than this many voxels are dropped (they would jump across gaps)."""
    colour_weight: float = 20.0
    """How much a colour step (RGB in [0, 1], Euclidean) multiplies an edge's cost: exp(w * step)."""
    max_colour_step: float = 10.0
    """Edges whose colour step exceeds this are cut (RGB distance in [0, 1] units; >= 1.8 cuts none)."""
    click_colour_weight: float = 40.0
    """Edges into a point whose colour is far from every positive click's photo colour cost
    exp(w * that RGB distance) times more (0 = off)."""
    max_cost_cm: float = 80.0
    """Surface points farther (in cost, cm) from every seed stay background."""
    class_max_cost_cm: Tuple[Tuple[str, float], ...] = ()
    """Per-class cost limits (cm) that replace `max_cost_cm` for targets of that label, e.g. (("grain", 2.0),)."""
    negative_rounds: int = 3
    """At most this many growths with background seeds from negative clicks that their own target reached."""
    min_opacity: float = 0.3
    """Pixels whose rendered opacity (inside the plant's box) is below this get no label."""
    min_cloud_opacity: float = 0.1
    """Pixels at least this opaque join the surface cloud and seed clicks: faint thin organs still get a node."""
    carry_tolerance_voxels: float = 2.5
    """A pixel takes the label of the nearest cloud point within this many voxels."""
    refine_radius_px: int = 0
    """Half-size of the refinement window in pixels (0 = no refinement)."""
    refine_bins: int = 12
    """Colour histogram bins per RGB channel of the refinement's per-label colour models."""
    refine_margin: float = 0.7
    """A pixel changes label when the new label's colour model beats its own by this log-likelihood ratio."""
    refine_iterations: int = 2
    """Rounds of refinement (a label moves at most `refine_radius_px` per round)."""
    refine_depth: bool = True
    """Slide the field's surface points along their rays to where the photos agree (`surface/refine.py`)
    before building the surface cloud."""
    warn_photo_error: float = 12.0
    """Warn when the field's renders differ from the photos by more than this mean absolute error (RGB 0-255)."""

    def max_cost_for(self, label: str) -> float:
        """Cost limit (cm) of a target with this label."""
        return dict(self.class_max_cost_cm).get(label.lower(), self.max_cost_cm)


@dataclass
class SurfaceCloud:
    """Voxel-averaged surface points of all frames (dataset frame)."""

    points: np.ndarray
    colours: np.ndarray
    """[M, 3] float in [0, 1] from the photos."""
    tree: cKDTree


def build_surface_cloud(
    surfaces: List[FrameSurface], images: List[np.ndarray], voxel: float, min_opacity: float
) -> SurfaceCloud:
    """Voxel-average the opaque surface points of every frame, coloured by the photos (voxel in dataset units)."""
    points, colours = [], []
    for surface, image in zip(surfaces, images):
        opaque = (surface.accumulation >= min_opacity) & np.isfinite(surface.points_dataset).all(axis=-1)
        points.append(surface.points_dataset[opaque])
        colours.append(image[:: surface.stride, :: surface.stride][opaque].astype(np.float32) / 255.0)
    mean_points, mean_colours = voxel_average(np.concatenate(points), voxel, np.concatenate(colours))
    return SurfaceCloud(points=mean_points, colours=mean_colours, tree=cKDTree(mean_points))


def surface_graph(
    cloud: SurfaceCloud, neighbours: int, max_edge: float, colour_weight: float, max_colour_step: float = 10.0
) -> csr_matrix:
    """Symmetric kNN graph with cost = length * exp(colour_weight * colour step); colour cliffs cut."""
    k = min(neighbours + 1, len(cloud.points))
    distances, indices = cloud.tree.query(cloud.points, k=k)
    distances, indices = distances.reshape(len(cloud.points), k), indices.reshape(len(cloud.points), k)
    rows = np.repeat(np.arange(len(cloud.points)), k - 1)
    cols = indices[:, 1:].reshape(-1)
    lengths = distances[:, 1:].reshape(-1)
    keep = np.isfinite(lengths) & (lengths <= max_edge) & (cols < len(cloud.points))
    rows, cols, lengths = rows[keep], cols[keep], lengths[keep]
    step = np.linalg.norm(cloud.colours[rows] - cloud.colours[cols], axis=1)
    keep = step <= max_colour_step
    rows, cols, lengths, step = rows[keep], cols[keep], lengths[keep], step[keep]
    cost = np.maximum(lengths, 1e-9) * np.exp(colour_weight * step)
    graph = csr_matrix((cost, (rows, cols)), shape=(len(cloud.points),) * 2)
    return graph.maximum(graph.T)


def prompt_clicks(prompt: FramePrompt) -> List[Tuple[Tuple[float, float], bool]]:
    """((x, y) in pixels, positive) of every click of a key-frame prompt; a box without positive
    clicks contributes its centre as a positive click."""
    clicks = [((float(x), float(y)), bool(label)) for (x, y), label in zip(prompt.points_px.tolist(), prompt.point_labels.tolist())]
    if prompt.box_px is not None and not any(positive for _, positive in clicks):
        x0, y0, x1, y1 = prompt.box_px
        clicks.append((((x0 + x1) / 2, (y0 + y1) / 2), True))
    return clicks


def positive_click_colours(prompts: PromptSet, images: List[np.ndarray]) -> np.ndarray:
    """[K, 3] photo colours (RGB in [0, 1]) under every positive click (`prompt_clicks`)."""
    colours = []
    for target in prompts.targets:
        for prompt in target.prompts:
            image = images[prompt.frame_index]
            for (x, y), positive in prompt_clicks(prompt):
                if positive:
                    row, col = min(int(y), image.shape[0] - 1), min(int(x), image.shape[1] - 1)
                    colours.append(image[row, col].astype(np.float64) / 255.0)
    return np.asarray(colours, dtype=np.float64).reshape(-1, 3)


def weight_by_click_colours(graph: csr_matrix, colours: np.ndarray, click_colours: np.ndarray, weight: float) -> csr_matrix:
    """The graph with each edge's cost times exp(weight * d), d the RGB distance of its less click-like end
    to the nearest click colour: the targets' own colours stay cheap, the pot's and the soil's do not."""
    if weight <= 0 or len(click_colours) == 0:
        return graph
    distance, _ = cKDTree(click_colours).query(colours)
    edges = graph.tocoo()
    factor = np.exp(weight * np.maximum(distance[edges.row], distance[edges.col]))
    return csr_matrix((edges.data * factor, (edges.row, edges.col)), shape=graph.shape)


def grow_labels(
    graph: csr_matrix, seed_nodes: np.ndarray, seed_labels: np.ndarray, max_cost: "float | np.ndarray"
) -> np.ndarray:
    """Multi-source Dijkstra: each node takes the label of its cheapest seed, or background beyond that seed's limit.

    `max_cost` is one limit or one per seed (graph cost units); a node shared by several seeds
    keeps the first seed's label and limit.
    """
    labels = np.full(graph.shape[0], BACKGROUND, dtype=np.int64)
    if len(seed_nodes) == 0:
        return labels
    limits = np.broadcast_to(np.asarray(max_cost, dtype=np.float64), (len(seed_nodes),))
    unique_nodes, first = np.unique(seed_nodes, return_index=True)
    cost, _, sources = dijkstra(graph, directed=False, indices=unique_nodes, min_only=True, return_predecessors=True)
    position = np.full(graph.shape[0], -1, dtype=np.int64)
    position[unique_nodes] = np.arange(len(unique_nodes))
    reached = (sources >= 0) & np.isfinite(cost)
    seed_of = np.where(reached, position[np.maximum(sources, 0)], -1)
    reached &= seed_of >= 0
    source_label = seed_labels[first]
    source_limit = limits[first]
    reached[reached] &= cost[reached] <= source_limit[seed_of[reached]]
    labels[reached] = source_label[seed_of[reached]]
    return labels


def grow_with_negatives(
    graph: csr_matrix,
    positives: Sequence[Tuple[int, int, float]],
    negatives: Sequence[Tuple[int, int]],
    background_limit: float,
    rounds: int,
) -> np.ndarray:
    """Growth from (node, target, limit) positives; (node, target) negatives that their own target claims turn background.

    Background seeds grow like targets (limit `background_limit`), so they take the region
    around the negative click away from the target that reached it; repeated until no
    negative click is claimed by its own target, at most `rounds` extra growths.
    """
    nodes = np.array([n for n, _, _ in positives], dtype=np.int64)
    seed_labels = np.array([t for _, t, _ in positives], dtype=np.int64)
    limits = np.array([c for _, _, c in positives], dtype=np.float64)
    labels = grow_labels(graph, nodes, seed_labels, limits)
    background: set = set()
    positive_nodes = set(nodes.tolist())
    for _ in range(rounds):
        new = {n for n, target in negatives if labels[n] == target and n not in positive_nodes} - background
        if not new:
            break
        background |= new
        extra = np.array(sorted(background), dtype=np.int64)
        labels = grow_labels(
            graph,
            np.concatenate([nodes, extra]),
            np.concatenate([seed_labels, np.full(len(extra), BACKGROUND)]),
            np.concatenate([limits, np.full(len(extra), background_limit)]),
        )
    return labels


def carry_labels(
    points: np.ndarray, opaque: np.ndarray, tree: cKDTree, node_labels: np.ndarray, tolerance: float
) -> np.ndarray:
    """[H, W] uint16 label image: each opaque pixel's surface point takes its nearest cloud node's label within `tolerance`."""
    out = np.zeros(opaque.shape, dtype=np.uint16)
    if not opaque.any():
        return out
    distance, node = tree.query(points[opaque], distance_upper_bound=tolerance)
    found = np.isfinite(distance)
    values = np.zeros(len(node), dtype=np.uint16)
    values[found] = node_labels[node[found]]
    out[opaque] = values
    return out


def colour_histograms(labels: np.ndarray, image: np.ndarray, bins: int, smooth_bins: float = 1.0) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-label colour likelihood of one frame: (labels present, [K, bins^3] log p(colour | label), each pixel's bin).

    Photo RGB is binned `bins` per channel; each label's histogram is smoothed by a Gaussian of
    `smooth_bins` bins and floored, so a colour a label never shows is unlikely, not impossible.
    """
    present, compact = np.unique(labels, return_inverse=True)
    compact = compact.reshape(-1)
    index = np.minimum(image.reshape(-1, 3).astype(np.int64) * bins // 256, bins - 1)
    flat = (index[:, 0] * bins + index[:, 1]) * bins + index[:, 2]
    counts = np.bincount(compact * bins**3 + flat, minlength=len(present) * bins**3).astype(np.float64)
    hist = ndimage.gaussian_filter(counts.reshape(len(present), bins, bins, bins), sigma=(0, smooth_bins, smooth_bins, smooth_bins))
    hist = hist.reshape(len(present), -1)
    hist = hist / np.maximum(hist.sum(axis=1, keepdims=True), 1e-12) + 1e-5
    return present, np.log(hist), flat.reshape(labels.shape)


def refine_labels(
    labels: np.ndarray, image: np.ndarray, radius: int, bins: int = 12, margin: float = 0.7, iterations: int = 2
) -> np.ndarray:
    """Colour-aware relabelling near boundaries, where depth and voxels are coarser than a pixel.

    Each label of the frame (background 0 included) gets a colour model from its own pixels
    (`colour_histograms`). A pixel whose (2 radius + 1)^2 window holds another label moves to
    the label of that window whose model explains its photo colour best, if that beats its
    current label's by more than `margin` (natural log of the likelihood ratio). So a label that
    stops short of its colour edge grows up to it, a label spilled onto another colour loses
    it, and between labels of one colour (leaf beside leaf) nothing moves. Repeated
    `iterations` times (a label travels at most radius pixels per round).
    """
    if radius <= 0 or iterations <= 0:
        return labels
    height, width = labels.shape
    size = 2 * radius + 1
    out = labels.copy()
    for _ in range(iterations):
        band = ndimage.maximum_filter(out, size=size) != ndimage.minimum_filter(out, size=size)
        ys, xs = np.nonzero(band)
        if len(ys) == 0:
            break
        present, log_p, pixel_bin = colour_histograms(out, image, bins)
        compact = np.searchsorted(present, out)
        near = np.zeros((len(ys), len(present)), dtype=bool)
        rows = np.arange(len(ys))
        for dy in range(-radius, radius + 1):
            for dx in range(-radius, radius + 1):
                y2 = np.clip(ys + dy, 0, height - 1)
                x2 = np.clip(xs + dx, 0, width - 1)
                near[rows, compact[y2, x2]] = True
        score = np.where(near, log_p[:, pixel_bin[ys, xs]].T, -np.inf)
        current = compact[ys, xs]
        best = np.argmax(score, axis=1)
        move = score[rows, best] > score[rows, current] + margin
        if not move.any():
            break
        out = out.copy()
        out[ys[move], xs[move]] = present[best[move]].astype(out.dtype)
    return out


def prompt_seeds(
    prompts: PromptSet, surfaces: List[FrameSurface], cloud: SurfaceCloud, min_opacity: float, tolerance: float
) -> Tuple[List[Tuple[int, int]], List[Tuple[int, int]]]:
    """(cloud node, target id) of every positive and every negative click that lands on the surface.

    A box without positive clicks contributes its centre as a positive click.
    """
    positives: List[Tuple[int, int]] = []
    negatives: List[Tuple[int, int]] = []
    for target in prompts.targets:
        for prompt in target.prompts:
            surface = surfaces[prompt.frame_index]
            for (x, y), positive in prompt_clicks(prompt):
                row = min(int(y) // surface.stride, surface.accumulation.shape[0] - 1)
                col = min(int(x) // surface.stride, surface.accumulation.shape[1] - 1)
                if surface.accumulation[row, col] < min_opacity:
                    continue
                distance, node = cloud.tree.query(surface.points_dataset[row, col])
                if distance <= tolerance:
                    (positives if positive else negatives).append((int(node), target.id))
    return positives, negatives


def photo_error(surfaces: List[FrameSurface], images: List[np.ndarray]) -> float:
    """Mean absolute RGB difference (0-255) between the field's renders and the photos at the rendered pixels."""
    total, count = 0.0, 0
    for surface, image in zip(surfaces, images):
        photo = image[:: surface.stride, :: surface.stride][: surface.rgb.shape[0], : surface.rgb.shape[1]]
        total += float(np.abs(surface.rgb.astype(np.float32) - photo.astype(np.float32)).sum())
        count += photo.size
    return total / max(count, 1)


@ieee_floats()
def segment_surfaces(
    surfaces: List[FrameSurface], images: List[np.ndarray], prompts: PromptSet, config: WeightFreeConfig, units_per_cm_: float
) -> FrameLabels:
    """Steps 1-6 of the module docstring on rendered surfaces (dataset units = `units_per_cm_` per cm)."""
    cfg = config
    voxel = cfg.voxel_cm * units_per_cm_
    tolerance = cfg.carry_tolerance_voxels * voxel
    error = photo_error(surfaces, images)
    if error > cfg.warn_photo_error:
        warnings.warn(
            f"weight-free: the field's renders differ from the photos by {error:.1f}/255 on average "
            f"(> {cfg.warn_photo_error:g}); its surface is likely wrong and the masks will be poor: train longer",
            stacklevel=2,
        )
    cloud = build_surface_cloud(surfaces, images, voxel, cfg.min_cloud_opacity)
    if len(cloud.points) == 0:
        raise ValueError(
            f"weight-free: no frame renders anything inside the plant's box with opacity >= "
            f"{cfg.min_cloud_opacity:g}, so there is no surface to grow the clicks over: the field is not "
            f"trained enough (train longer) or the box misses the plant"
        )
    graph = surface_graph(cloud, cfg.neighbours, cfg.max_edge_voxels * voxel, cfg.colour_weight, cfg.max_colour_step)
    graph = weight_by_click_colours(graph, cloud.colours, positive_click_colours(prompts, images), cfg.click_colour_weight)
    positives, negatives = prompt_seeds(prompts, surfaces, cloud, cfg.min_cloud_opacity, tolerance)
    limit_of: Dict[int, float] = {t.id: cfg.max_cost_for(t.label) * units_per_cm_ for t in prompts.targets}
    labels = grow_with_negatives(
        graph,
        [(n, t, limit_of[t]) for n, t in positives],
        negatives,
        cfg.max_cost_cm * units_per_cm_,
        cfg.negative_rounds,
    )
    out: FrameLabels = {}
    for i, (surface, image) in enumerate(zip(surfaces, images)):
        opaque = surface.accumulation >= cfg.min_opacity
        label = carry_labels(surface.points_dataset, opaque, cloud.tree, labels, tolerance)
        if surface.stride > 1:
            label = np.repeat(np.repeat(label, surface.stride, axis=0), surface.stride, axis=1)
            label = label[: image.shape[0], : image.shape[1]]
        out[i] = refine_labels(label, image, cfg.refine_radius_px, cfg.refine_bins, cfg.refine_margin, cfg.refine_iterations)
    return out

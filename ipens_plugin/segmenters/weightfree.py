"""A segmenter that needs no learned weights: clicks grow over the radiance field's surface.

SAM2 carries masks through a video with a learned memory. Here the trained radiance
field plays that role: it knows the 3D surface behind every pixel of every frame.

1. Surface: every frame is rendered once; each opaque pixel's median-depth point (dataset
   frame) joins a surface cloud, voxel-averaged, with the photo's colour.
2. Seeds: each click of each target is lifted to the surface point under it.
3. Growth: all targets grow at once over a k-nearest-neighbour graph of the surface by
   multi-source Dijkstra; an edge costs its length times exp(colour_weight * colour step),
   so fronts cross colour edges (grain to branch, leaf to wall) reluctantly, and every
   surface point goes to the target whose seeds reach it cheapest, within `max_cost_cm`.
4. Negative clicks: a negative click of target A that A's front reached becomes a
   background seed and the growth is run again — "not this target" is kept exactly,
   while a negative click lying on another target leaves that target alone.
5. Carry: each frame's label image is the label of the surface point under each pixel
   (nearest cloud point within tolerance), so occlusion is handled by the field's depth.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Dict, List, Tuple

import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra
from scipy.spatial import cKDTree
from tqdm import tqdm

from ipens_plugin.field_views import FieldViews, FrameSurface
from ipens_plugin.prompts import PromptSet
from ipens_plugin.segmenters.base import FrameLabels, FrameSource, Segmenter
from ipens_plugin.traits.preprocess import units_per_cm

BACKGROUND = 0


@dataclass(frozen=True)
class WeightFreeConfig:
    """Sizes are in centimetres and converted with the dataset's units."""

    voxel_cm: float = 0.2
    """Voxel edge of the surface cloud."""
    neighbours: int = 10
    """k of the surface graph."""
    max_edge_voxels: float = 3.0
    """Graph edges longer than this many voxels are dropped (they would jump across gaps)."""
    colour_weight: float = 6.0
    """How much a colour step (RGB in [0, 1], Euclidean) multiplies an edge's cost: exp(w * step)."""
    max_cost_cm: float = 80.0
    """Surface points farther (in cost) from every seed stay background."""
    min_opacity: float = 0.5
    """Pixels whose rendered opacity is below this are not surface."""
    carry_tolerance_voxels: float = 2.5
    """A pixel takes the label of the nearest cloud point within this many voxels."""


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
    """Voxel-average the opaque surface points of every frame, coloured by the photos."""
    points, colours = [], []
    for surface, image in zip(surfaces, images):
        opaque = (surface.accumulation >= min_opacity) & np.isfinite(surface.points_dataset).all(axis=-1)
        points.append(surface.points_dataset[opaque])
        colours.append(image[:: surface.stride, :: surface.stride][opaque].astype(np.float32) / 255.0)
    all_points = np.concatenate(points).astype(np.float64)
    all_colours = np.concatenate(colours)
    keys = np.floor(all_points / voxel).astype(np.int64)
    _, inverse, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
    inverse = inverse.reshape(-1)
    n = counts.shape[0]
    mean_points = np.zeros((n, 3))
    mean_colours = np.zeros((n, 3))
    np.add.at(mean_points, inverse, all_points)
    np.add.at(mean_colours, inverse, all_colours)
    mean_points /= counts[:, None]
    mean_colours /= counts[:, None]
    return SurfaceCloud(points=mean_points, colours=mean_colours, tree=cKDTree(mean_points))


def surface_graph(cloud: SurfaceCloud, neighbours: int, max_edge: float, colour_weight: float) -> csr_matrix:
    """Symmetric kNN graph with cost = length * exp(colour_weight * colour step)."""
    distances, indices = cloud.tree.query(cloud.points, k=neighbours + 1)
    rows = np.repeat(np.arange(len(cloud.points)), neighbours)
    cols = indices[:, 1:].reshape(-1)
    lengths = distances[:, 1:].reshape(-1)
    keep = np.isfinite(lengths) & (lengths <= max_edge) & (cols < len(cloud.points))
    rows, cols, lengths = rows[keep], cols[keep], lengths[keep]
    step = np.linalg.norm(cloud.colours[rows] - cloud.colours[cols], axis=1)
    cost = np.maximum(lengths, 1e-9) * np.exp(colour_weight * step)
    graph = csr_matrix((cost, (rows, cols)), shape=(len(cloud.points),) * 2)
    return graph.maximum(graph.T)


def grow_labels(graph: csr_matrix, seed_nodes: np.ndarray, seed_labels: np.ndarray, max_cost: float) -> np.ndarray:
    """Multi-source Dijkstra: each node takes the label of its cheapest seed, or background beyond max_cost."""
    labels = np.full(graph.shape[0], BACKGROUND, dtype=np.int64)
    if len(seed_nodes) == 0:
        return labels
    unique_nodes, first = np.unique(seed_nodes, return_index=True)
    cost, _, sources = dijkstra(graph, directed=False, indices=unique_nodes, min_only=True, return_predecessors=True)
    label_of_source = dict(zip(unique_nodes.tolist(), seed_labels[first].tolist()))
    reached = (sources >= 0) & np.isfinite(cost) & (cost <= max_cost)
    labels[reached] = [label_of_source[s] for s in sources[reached]]
    return labels


class WeightFreeSegmenter(Segmenter):
    """Clicks grown over the radiance field's surface, carried to every frame through its depth."""

    name = "weightfree"
    depends_on_field = True

    def __init__(self, views: FieldViews, config: WeightFreeConfig = WeightFreeConfig()) -> None:
        self.views = views
        self.config = config

    def cache_key(self) -> str:
        return f"weightfree({self.config})"

    def segment(self, frames: FrameSource, prompts: PromptSet) -> FrameLabels:
        cfg = self.config
        scale, _ = units_per_cm(self.views.frames.units)
        voxel = cfg.voxel_cm * scale
        surfaces = [self.views.render(i) for i in tqdm(range(len(frames)), desc="weight-free: rendering frames")]
        images = [frames.image(i) for i in range(len(frames))]
        cloud = build_surface_cloud(surfaces, images, voxel, cfg.min_opacity)
        graph = surface_graph(cloud, cfg.neighbours, cfg.max_edge_voxels * voxel, cfg.colour_weight)
        positives, negatives = self._seeds(prompts, surfaces, cloud, voxel)
        nodes = np.array([n for n, _ in positives], dtype=np.int64)
        seed_labels = np.array([t for _, t in positives], dtype=np.int64)
        labels = grow_labels(graph, nodes, seed_labels, cfg.max_cost_cm * scale)
        background = [n for n, target in negatives if labels[n] == target]
        if background:
            nodes = np.concatenate([nodes, np.array(background, dtype=np.int64)])
            seed_labels = np.concatenate([seed_labels, np.full(len(background), BACKGROUND)])
            labels = grow_labels(graph, nodes, seed_labels, cfg.max_cost_cm * scale)
        return {
            i: self._carry(surface, cloud, labels, cfg.carry_tolerance_voxels * voxel)
            for i, surface in enumerate(surfaces)
        }

    def _seeds(
        self, prompts: PromptSet, surfaces: List[FrameSurface], cloud: SurfaceCloud, voxel: float
    ) -> Tuple[List[Tuple[int, int]], List[Tuple[int, int]]]:
        """(cloud node, target id) of every positive and every negative click that lands on the surface."""
        positives: List[Tuple[int, int]] = []
        negatives: List[Tuple[int, int]] = []
        for target in prompts.targets:
            for prompt in target.prompts:
                surface = surfaces[prompt.frame_index]
                clicks = list(zip(prompt.points_px.tolist(), prompt.point_labels.tolist()))
                if prompt.box_px is not None and not (prompt.point_labels == 1).any():
                    x0, y0, x1, y1 = prompt.box_px
                    clicks.append(([(x0 + x1) / 2, (y0 + y1) / 2], 1))
                for (x, y), positive in clicks:
                    node = self._node_under(surface, x, y, cloud, voxel)
                    if node is not None:
                        (positives if positive else negatives).append((node, target.id))
        return positives, negatives

    def _node_under(self, surface: FrameSurface, x: float, y: float, cloud: SurfaceCloud, voxel: float):
        row = min(int(y) // surface.stride, surface.accumulation.shape[0] - 1)
        col = min(int(x) // surface.stride, surface.accumulation.shape[1] - 1)
        if surface.accumulation[row, col] < self.config.min_opacity:
            return None
        distance, node = cloud.tree.query(surface.points_dataset[row, col])
        return int(node) if distance <= self.config.carry_tolerance_voxels * voxel else None

    def _carry(self, surface: FrameSurface, cloud: SurfaceCloud, labels: np.ndarray, tolerance: float) -> np.ndarray:
        """Label image of one frame: the label of the surface point under each pixel."""
        height, width = surface.accumulation.shape
        out = np.zeros((height, width), dtype=np.uint16)
        opaque = surface.accumulation >= self.config.min_opacity
        distance, node = cloud.tree.query(surface.points_dataset[opaque], distance_upper_bound=tolerance)
        found = np.isfinite(distance)
        values = np.zeros(len(node), dtype=np.uint16)
        values[found] = labels[node[found]]
        out[opaque] = values
        return out

"""The weight-free segmenter's pure steps on small arrays with known answers (no field, no training)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from ipens_plugin.surface.frame_surface import FrameSurface
from ipens_plugin.formats.prompts import FramePrompt, PromptSet, TargetPrompts
from ipens_plugin.segmenters.weightfree.growth import (
    BACKGROUND,
    SurfaceCloud,
    WeightFreeConfig,
    build_surface_cloud,
    carry_labels,
    grow_labels,
    grow_with_negatives,
    photo_error,
    positive_click_colours,
    refine_labels,
    segment_surfaces,
    surface_graph,
    weight_by_click_colours,
)

RED, BLUE, GREY = (0.9, 0.1, 0.1), (0.1, 0.2, 0.9), (0.5, 0.5, 0.5)


def plane_cloud(colour_of) -> SurfaceCloud:
    """Points on a 0.1-spaced grid of the z = 0 plane, x in [0, 4), y in [0, 1), coloured by `colour_of(x, y)`."""
    xs, ys = np.meshgrid(np.arange(40) * 0.1, np.arange(10) * 0.1, indexing="ij")
    points = np.stack([xs.ravel(), ys.ravel(), np.zeros(xs.size)], axis=1)
    colours = np.array([colour_of(x, y) for x, y, _ in points], dtype=np.float64)
    return SurfaceCloud(points=points, colours=colours, tree=cKDTree(points))


def node_at(cloud: SurfaceCloud, x: float, y: float) -> int:
    return int(cloud.tree.query([x, y, 0.0])[1])


def test_two_touching_blobs_of_different_colour_grow_into_two_labels():
    cloud = plane_cloud(lambda x, y: RED if x < 2.0 else BLUE)
    graph = surface_graph(cloud, neighbours=8, max_edge=0.25, colour_weight=6.0)
    # Both seeds sit left of centre: without the colour term target 2 would take x in ~[1.5, 2).
    seeds = np.array([node_at(cloud, 0.2, 0.5), node_at(cloud, 2.1, 0.5)])
    labels = grow_labels(graph, seeds, np.array([1, 2]), max_cost=100.0)
    left = cloud.points[:, 0] < 2.0
    assert (labels[left] == 1).all()
    assert (labels[~left] == 2).all()


def test_colour_cliff_cut_keeps_a_lone_target_out_of_another_colour():
    cloud = plane_cloud(lambda x, y: RED if x < 2.0 else BLUE)
    open_graph = surface_graph(cloud, neighbours=8, max_edge=0.25, colour_weight=6.0)
    cut_graph = surface_graph(cloud, neighbours=8, max_edge=0.25, colour_weight=6.0, max_colour_step=0.5)
    seed = np.array([node_at(cloud, 0.2, 0.5)])
    left = cloud.points[:, 0] < 2.0
    assert (grow_labels(open_graph, seed, np.array([1]), 100.0) == 1).all()
    cut = grow_labels(cut_graph, seed, np.array([1]), 100.0)
    assert (cut[left] == 1).all() and (cut[~left] == BACKGROUND).all()


def test_click_colours_keep_a_front_off_a_colour_no_click_shows():
    # a green leaf (x < 1) fading over a soft ramp into a dark pot: no colour step is steep
    def colour(x: float, y: float) -> tuple:
        t = min(max((x - 1.0) / 1.0, 0.0), 1.0)
        return tuple(np.array([0.2, 0.6, 0.2]) * (1 - t) + np.array([0.1, 0.1, 0.1]) * t)

    cloud = plane_cloud(colour)
    graph = surface_graph(cloud, neighbours=8, max_edge=0.25, colour_weight=20.0)
    photo = np.zeros((4, 4, 3), np.uint8)
    photo[1, 2] = (51, 153, 51)  # the leaf's colour under the click
    prompts = PromptSet(targets=(TargetPrompts(1, "leaf", (FramePrompt(0, np.array([[2, 1]], np.float32), np.array([1])),)),))
    clicks = positive_click_colours(prompts, [photo])
    np.testing.assert_allclose(clicks, [[0.2, 0.6, 0.2]])
    seed = np.array([node_at(cloud, 0.2, 0.5)])
    pot = cloud.points[:, 0] >= 2.0
    plain = grow_labels(graph, seed, np.array([1]), max_cost=20.0)
    assert (plain[pot] == 1).all()  # the ramp lets the leaf flood the pot
    weighted = grow_labels(weight_by_click_colours(graph, cloud.colours, clicks, 40.0), seed, np.array([1]), max_cost=20.0)
    leaf = cloud.points[:, 0] < 1.0
    assert (weighted[leaf] == 1).all() and (weighted[pot] == BACKGROUND).all()


def test_per_seed_cost_limits():
    cloud = plane_cloud(lambda x, y: GREY)
    graph = surface_graph(cloud, neighbours=8, max_edge=0.25, colour_weight=0.0)
    seeds = np.array([node_at(cloud, 0.0, 0.0), node_at(cloud, 3.9, 0.0)])
    labels = grow_labels(graph, seeds, np.array([1, 2]), np.array([0.55, 100.0]))
    near_first = np.linalg.norm(cloud.points - cloud.points[seeds[0]], axis=1)
    # Target 1 keeps only what lies within its limit (graph paths are >= straight-line length).
    assert (labels[near_first > 0.55] != 1).all()
    assert (labels[near_first < 0.25] == 1).all()
    assert (labels == 2).sum() > (labels == 1).sum() > 0


def test_negative_click_removes_a_region_from_its_target_but_not_from_another():
    # Grey strip x < 3 (target 1's seed at x = 0.2), a red patch x >= 3 (target 2's seed).
    cloud = plane_cloud(lambda x, y: GREY if x < 3.0 else RED)
    graph = surface_graph(cloud, neighbours=8, max_edge=0.25, colour_weight=6.0)
    positives = [(node_at(cloud, 0.2, 0.5), 1, 100.0), (node_at(cloud, 3.5, 0.5), 2, 100.0)]
    before = grow_with_negatives(graph, positives, [], background_limit=100.0, rounds=3)
    assert before[node_at(cloud, 2.0, 0.5)] == 1
    # Target 1 says "not here" at x = 2.5 (its own region) and at x = 3.7 (target 2's).
    negatives = [(node_at(cloud, 2.5, 0.5), 1), (node_at(cloud, 3.7, 0.5), 1)]
    after = grow_with_negatives(graph, positives, negatives, background_limit=100.0, rounds=3)
    assert after[node_at(cloud, 2.5, 0.5)] == BACKGROUND
    assert after[node_at(cloud, 0.2, 0.5)] == 1
    assert after[node_at(cloud, 1.0, 0.5)] == 1
    red = cloud.points[:, 0] >= 3.0
    assert (after[red] == before[red]).all() and (after[red] == 2).all()


def flat_surface(points: np.ndarray, stride: int = 1) -> FrameSurface:
    h, w = points.shape[:2]
    return FrameSurface(
        points_dataset=points.astype(np.float32),
        z_depth=np.zeros((h, w), np.float32),
        rgb=np.zeros((h, w, 3), np.uint8),
        accumulation=np.ones((h, w), np.float32),
        stride=stride,
    )


def test_build_surface_cloud_averages_points_and_colours_per_voxel():
    points = np.array([[[0.1, 0.1, 0.1], [0.3, 0.3, 0.3]], [[1.2, 0.1, 0.1], [5.0, 5.0, 5.0]]])
    image = np.array([[[0, 0, 0], [255, 255, 255]], [[255, 0, 0], [0, 0, 0]]], dtype=np.uint8)
    surface = flat_surface(points)
    surface.accumulation[1, 1] = 0.1  # transparent: left out
    cloud = build_surface_cloud([surface, flat_surface(points[:1, :1] + 0.4)], [image, image[:1, :1]], 1.0, 0.5)
    assert len(cloud.points) == 2
    order = np.argsort(cloud.points[:, 0])
    np.testing.assert_allclose(cloud.points[order[0]], [(0.1 + 0.3 + 0.5) / 3] * 3, atol=1e-6)
    np.testing.assert_allclose(cloud.colours[order[0]], [1 / 3] * 3, atol=1e-6)
    np.testing.assert_allclose(cloud.points[order[1]], [1.2, 0.1, 0.1], atol=1e-6)
    np.testing.assert_allclose(cloud.colours[order[1]], [1, 0, 0], atol=1e-6)


def test_carry_labels_follows_depth_so_an_occluder_hides_a_target():
    # Cloud: target 5 on the z = 10 plane (x in [0, 2]), an unlabelled occluder at z = 5 over x in [0, 1].
    back = np.array([[x, 0.0, 10.0] for x in np.linspace(0, 2, 21)])
    front = np.array([[x, 0.0, 5.0] for x in np.linspace(0, 1, 11)])
    points = np.concatenate([back, front])
    node_labels = np.concatenate([np.full(len(back), 5), np.full(len(front), BACKGROUND)])
    tree = cKDTree(points)
    # A frame whose pixels see x = 0..2 at depth 5 where the occluder is and depth 10 elsewhere.
    xs = np.linspace(0, 2, 9)
    pixel_points = np.array([[[x, 0.0, 5.0 if x <= 1.0 else 10.0] for x in xs]])
    opaque = np.ones((1, 9), bool)
    opaque[0, -1] = False
    label = carry_labels(pixel_points, opaque, tree, node_labels, tolerance=0.2)
    assert label.dtype == np.uint16
    np.testing.assert_array_equal(label[0], [0, 0, 0, 0, 0, 5, 5, 5, 0])
    # Far from every node (beyond tolerance) is no label either.
    far = carry_labels(pixel_points + np.array([0, 3.0, 0]), opaque, tree, node_labels, tolerance=0.2)
    assert (far == 0).all()


def test_refine_moves_a_boundary_onto_the_colour_edge():
    image = np.zeros((12, 12, 3), np.uint8)
    image[:, :6] = (30, 160, 40)  # green target left of column 6
    image[:, 6:] = (90, 90, 200)
    labels = np.zeros((12, 12), np.uint16)
    labels[:, :4] = 3  # carried labels stop two columns short and spill into one stripe
    labels[:2, 6:8] = 3
    refined = refine_labels(labels, image, radius=2, bins=8, margin=0.7, iterations=3)
    expected = np.zeros_like(labels)
    expected[:, :6] = 3
    np.testing.assert_array_equal(refined, expected)
    assert refine_labels(labels, image, radius=0) is labels


def test_segment_surfaces_end_to_end_on_a_rendered_plane():
    # One frame looking at the z = 0 plane: pixel (x, y) sees the point (x / 10, y / 10, 0).
    h, w = 20, 40
    ys, xs = np.mgrid[0:h, 0:w]
    points = np.stack([xs / 10.0, ys / 10.0, np.zeros_like(xs, dtype=float)], axis=-1)
    image = np.full((h, w, 3), 128, np.uint8)
    image[5:15, 5:15] = (220, 30, 30)
    image[5:15, 25:35] = (30, 30, 220)
    prompts = PromptSet(
        targets=(
            TargetPrompts(1, "leaf", (FramePrompt(0, np.array([[10, 10], [2, 2]], np.float32), np.array([1, 0])),)),
            TargetPrompts(2, "grain", (FramePrompt(0, np.array([[30, 10], [22, 10]], np.float32), np.array([1, 0])),)),
        )
    )
    config = WeightFreeConfig(voxel_cm=0.1, max_colour_step=0.5, max_cost_cm=100.0, refine_radius_px=1)
    labels = segment_surfaces([flat_surface(points)], [image], prompts, config, 1.0)
    truth = np.zeros((h, w), np.uint16)
    truth[5:15, 5:15] = 1
    truth[5:15, 25:35] = 2
    np.testing.assert_array_equal(labels[0], truth)


def test_cache_key_covers_every_setting():
    base = WeightFreeConfig()
    keys = {str(base)}
    for name, value in (("refine_radius_px", 3), ("class_max_cost_cm", (("grain", 1.0),)), ("max_colour_step", 0.3)):
        keys.add(str(WeightFreeConfig(**{name: value})))
    assert len(keys) == 4
    assert WeightFreeConfig(class_max_cost_cm=(("grain", 1.5),)).max_cost_for("Grain") == pytest.approx(1.5)
    assert WeightFreeConfig().max_cost_for("leaf") == WeightFreeConfig().max_cost_cm


def test_refine_leaves_labels_of_one_colour_alone():
    image = np.full((10, 10, 3), (30, 160, 40), np.uint8)
    image[:, 8:] = (90, 90, 200)
    labels = np.zeros((10, 10), np.uint16)
    labels[:, :3] = 1
    labels[:, 3:8] = 2  # two green leaves side by side, blue background
    np.testing.assert_array_equal(refine_labels(labels, image, radius=2, bins=8, iterations=3), labels)


def test_an_untrained_field_is_reported():
    points = np.zeros((4, 6, 3))
    points[..., 0] = np.arange(6) * 0.1
    surface = flat_surface(points)  # renders black
    photo = np.full((4, 6, 3), 100, np.uint8)
    assert photo_error([surface], [photo]) == pytest.approx(100.0)
    prompts = PromptSet(targets=(TargetPrompts(1, "leaf", (FramePrompt(0, np.array([[1, 1]], np.float32), np.array([1])),)),))
    with pytest.warns(UserWarning, match="train longer"):
        segment_surfaces([surface], [photo], prompts, WeightFreeConfig(voxel_cm=0.1), 1.0)


def test_a_field_that_renders_nothing_in_the_box_is_a_clear_error():
    surface = flat_surface(np.zeros((4, 6, 3)))
    surface.accumulation[:] = 0.0
    prompts = PromptSet(targets=(TargetPrompts(1, "leaf", (FramePrompt(0, np.array([[1, 1]], np.float32), np.array([1])),)),))
    with pytest.raises(ValueError, match="train longer"):
        segment_surfaces([surface], [np.zeros((4, 6, 3), np.uint8)], prompts, WeightFreeConfig(), 1.0)

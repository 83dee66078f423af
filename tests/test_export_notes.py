"""Prompted targets that end with no or few points are named, with where they were lost."""

from __future__ import annotations

import numpy as np

from ipens_plugin.surface.export import InstancePoints, sparse_target_notes


def test_every_kind_of_empty_target_gets_its_own_note() -> None:
    notes = sparse_target_notes(
        target_ids=[4, 9, 11, 12],
        n_points=[500, 0, 0, 0],
        surface_pixels=[1000, 0, 300, 300],
        max_scores=[0.9, -0.3, -0.05, 0.4],
    )
    assert 4 not in notes
    assert notes[9].startswith("no points") and "masks mark no surface" in notes[9]
    assert notes[11].startswith("no points") and "no voxel" in notes[11] and "-0.05" in notes[11]
    assert notes[12].startswith("no points") and "falls in its voxels" in notes[12]


def test_few_points_is_judged_against_the_median_target() -> None:
    """Small and large organs keep about the same points per masked pixel; one far below is named."""
    surface = [100, 2000, 400, 800, 600]
    points = [50, 1000, 190, 410, 12]  # about 0.5 points per pixel, except the last (0.02)
    notes = sparse_target_notes([1, 2, 3, 4, 5], points, surface, [1.0] * 5)
    assert list(notes) == [5] and notes[5].startswith("few points: 12 for 600")
    # a grid lifted before the counts were kept: only empty targets can be judged
    assert sparse_target_notes([1, 2], [0, 3], [], [0.5, 0.5]) == {
        1: "no points: no opaque surface point of the exported frames falls in its voxels"}


def test_summary_counts_empty_and_sparse_targets() -> None:
    cloud = InstancePoints(points=np.zeros((5, 3), np.float32), colours=np.zeros((5, 3), np.uint8),
                           instance=np.array([0, 1, 1, 3, 0], np.int32), score=np.zeros(5, np.float32),
                           target_ids=[1, 2, 3], notes={2: "no points: ...", 3: "few points: ..."})
    line = cloud.summary()
    assert line.startswith("5 points, 3 of them in 3 targets; targets with no points: 1, with few points: 1")
    assert "instances.json" in line

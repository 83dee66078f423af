"""Voxel averaging: known means, order and cells (floor, also below zero)."""

from __future__ import annotations

import numpy as np
import pytest

from ipens_plugin.geometry.voxels import voxel_average


def test_means_of_points_and_values_per_voxel_in_index_order() -> None:
    points = np.array([[1.2, 0.1, 0.1], [0.1, 0.1, 0.1], [0.3, 0.9, 0.5], [-0.1, 0.2, 0.2], [1.8, 0.4, 0.3]])
    colours = np.array([[1, 0, 0], [0, 0, 0], [1, 1, 1], [0, 0, 1], [0, 1, 0]], np.float32)
    weights = np.array([2.0, 4.0, 6.0, 8.0, 10.0])
    mean_points, mean_colours, mean_weights = voxel_average(points, 1.0, colours, weights)
    # voxels (-1, 0, 0) < (0, 0, 0) < (1, 0, 0): -0.1 floors to -1, it does not join voxel 0
    np.testing.assert_allclose(mean_points, [[-0.1, 0.2, 0.2], [0.2, 0.5, 0.3], [1.5, 0.25, 0.2]], atol=1e-12)
    np.testing.assert_allclose(mean_colours, [[0, 0, 1], [0.5, 0.5, 0.5], [0.5, 0.5, 0]], atol=1e-12)
    np.testing.assert_allclose(mean_weights, [8.0, 5.0, 6.0], atol=1e-12)
    assert mean_points.dtype == mean_colours.dtype == np.float64


def test_voxel_edge_sets_the_cells() -> None:
    points = np.array([[0.0, 0.0, 0.0], [0.04, 0.0, 0.0], [0.06, 0.0, 0.0]])
    assert len(voxel_average(points, 0.05)[0]) == 2
    assert len(voxel_average(points, 0.1)[0]) == 1
    (empty,) = voxel_average(np.zeros((0, 3)), 0.1)
    assert empty.shape == (0, 3)


def test_bad_arguments_are_refused() -> None:
    with pytest.raises(ValueError, match="positive"):
        voxel_average(np.zeros((2, 3)), 0.0)
    with pytest.raises(ValueError, match="rows"):
        voxel_average(np.zeros((2, 3)), 1.0, np.zeros(3))

"""The export's vote at each point from the masks of the frames that see it (surface/view_votes.py), on cameras
around two points 3 mm apart: each gets its own target where a grid cell would hold both, frames that do not
see a point do not vote, and the score is the lifting's formula."""

import numpy as np
import pytest

from ipens_plugin.geometry.cameras import project_points
from ipens_plugin.surface.view_votes import view_vote_scores
from ipens_plugin.synth.boxscene import orbit_c2w_gl

INTRINSICS = np.array([400.0, 400.0, 80.0, 60.0])
SIZE_HW = (120, 160)
POINTS = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 0.3]])
"""Two points 0.3 cm apart (cm), one above the other: every camera of the orbit sees them a few pixels apart."""


def masks_of(points_channels, c2w):
    """Per frame, a channel map with a 3x3 px blob of each (point, channel) at the point's pixel."""
    labels = {}
    for k in range(len(c2w)):
        image = np.zeros(SIZE_HW, np.int16)
        for point, channel in points_channels:
            ((x, y),), _ = project_points(point[None], c2w[k], INTRINSICS)
            image[int(y) - 1 : int(y) + 2, int(x) - 1 : int(x) + 2] = channel
        labels[k] = image
    return labels


def no_occluders(n):
    return [np.full((SIZE_HW[0] // 2, SIZE_HW[1] // 2), np.inf, np.float32) for _ in range(n)]


def test_each_point_takes_the_target_its_views_mark():
    c2w = orbit_c2w_gl(8, radius=30.0, height=5.0)
    labels = masks_of([(POINTS[0], 1), (POINTS[1], 2)], c2w)
    scores, seen = view_vote_scores(POINTS, c2w, np.tile(INTRINSICS, (8, 1)), labels, no_occluders(8), 2,
                                    np.array([0.3, 0.3]), 0.5)
    assert seen.tolist() == [8, 8]
    np.testing.assert_allclose(scores, [[1.0, -0.3], [-0.3, 1.0]])


def test_frames_that_do_not_see_the_point_do_not_vote():
    c2w = orbit_c2w_gl(8, radius=30.0, height=5.0)
    labels = masks_of([(POINTS[0], 1)], c2w)
    occluders = no_occluders(8)
    for k in (0, 1, 2):  # a surface 10 cm in front of the point in three frames, whose masks say "none" there
        ((x, y),), z = project_points(POINTS[0][None], c2w[k], INTRINSICS)
        occluders[k][int(y) // 2, int(x) // 2] = z[0] - 10.0
        labels[k][:] = 0
    scores, seen = view_vote_scores(POINTS[:1], c2w, np.tile(INTRINSICS, (8, 1)), labels, occluders, 2,
                                    np.array([0.3]), 0.5)
    assert seen.tolist() == [5]
    np.testing.assert_allclose(scores, [[1.0]])


@pytest.mark.parametrize("lam", [0.05, 0.3, 1.0])
def test_score_is_the_lifting_formula_over_the_views_that_see_the_point(lam):
    c2w = orbit_c2w_gl(8, radius=30.0, height=5.0)
    labels = masks_of([(POINTS[0], 1)], c2w)
    for k in range(6):  # 2 of 8 views say the target
        labels[k][:] = 0
    scores, _ = view_vote_scores(POINTS[:1], c2w, np.tile(INTRINSICS, (8, 1)), labels, no_occluders(8), 2,
                                 np.array([lam]), 0.5)
    np.testing.assert_allclose(scores, [[(1 + lam) * 0.25 - lam]], rtol=1e-6)


def test_a_point_outside_every_frame_has_no_views():
    c2w = orbit_c2w_gl(4, radius=30.0, height=5.0)
    labels = masks_of([(POINTS[0], 1)], c2w)
    behind_all = np.array([[0.0, 0.0, 500.0]])  # far above: outside every frame
    scores, seen = view_vote_scores(behind_all, c2w, np.tile(INTRINSICS, (4, 1)), labels, no_occluders(4), 2,
                                    np.array([0.3]), 0.5)
    assert seen.tolist() == [0]
    np.testing.assert_allclose(scores, [[-0.3]])

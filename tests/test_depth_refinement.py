"""Depth refinement along rays on a rendered textured plane: off-surface points come back to it."""

import cv2
import numpy as np
import pytest

from ipens_plugin.surface.refine import DepthRefinement, neighbour_frames, refine_frames, refine_points_along_rays
from ipens_plugin.synth.scene import look_at

WIDTH, HEIGHT, FOCAL = 160, 120, 150.0
INTRINSICS = np.array([FOCAL, FOCAL, WIDTH / 2, HEIGHT / 2])
TEXTURE_CM = 40.0


def _texture(seed: int = 0, size: int = 512) -> np.ndarray:
    rng = np.random.default_rng(seed)
    coarse = cv2.resize(rng.uniform(0, 255, (48, 48, 3)).astype(np.float32), (size, size), interpolation=cv2.INTER_CUBIC)
    fine = cv2.GaussianBlur(rng.uniform(-50, 50, (size, size, 3)).astype(np.float32), (0, 0), 1.2)
    return np.clip(coarse + fine, 0, 255).astype(np.float32)


def _cameras(azimuths_deg) -> np.ndarray:
    """Cameras 60 cm from the origin, 45 degrees above the plane z = 0, looking at the origin."""
    poses = []
    for azimuth in np.radians(azimuths_deg):
        eye = 60.0 * np.array([np.cos(azimuth) * np.cos(np.pi / 4), np.sin(azimuth) * np.cos(np.pi / 4), np.sin(np.pi / 4)])
        poses.append(look_at(eye, np.zeros(3)))
    return np.stack(poses)


def _pixel_rays(c2w: np.ndarray, pixels: np.ndarray) -> np.ndarray:
    cam = np.stack([(pixels[:, 0] - WIDTH / 2) / FOCAL, -(pixels[:, 1] - HEIGHT / 2) / FOCAL, -np.ones(len(pixels))], -1)
    rays = cam @ c2w[:3, :3].T
    return rays / np.linalg.norm(rays, axis=1, keepdims=True)


def _plane_hits(c2w: np.ndarray, pixels: np.ndarray) -> np.ndarray:
    rays = _pixel_rays(c2w, pixels)
    t = -c2w[2, 3] / rays[:, 2]
    return c2w[:3, 3] + rays * t[:, None]


def _render(c2w: np.ndarray, texture: np.ndarray) -> np.ndarray:
    """[H, W, 3] uint8 photo of the textured plane (texture spans +-20 cm)."""
    jj, ii = np.meshgrid(np.arange(HEIGHT) + 0.5, np.arange(WIDTH) + 0.5, indexing="ij")
    hits = _plane_hits(c2w, np.stack([ii.ravel(), jj.ravel()], -1))
    size = texture.shape[0]
    map_x = ((hits[:, 0] + TEXTURE_CM / 2) / TEXTURE_CM * size - 0.5).reshape(HEIGHT, WIDTH).astype(np.float32)
    map_y = ((hits[:, 1] + TEXTURE_CM / 2) / TEXTURE_CM * size - 0.5).reshape(HEIGHT, WIDTH).astype(np.float32)
    return np.clip(cv2.remap(texture, map_x, map_y, cv2.INTER_LINEAR), 0, 255).round().astype(np.uint8)


@pytest.fixture(scope="module")
def plane_views():
    c2w = _cameras(np.arange(-40, 41, 10))
    texture = _texture()
    images = [_render(pose, texture) for pose in c2w]
    reference = 4  # azimuth 0
    rng = np.random.default_rng(1)
    pixels = rng.uniform([40, 30], [120, 90], (300, 2))
    truth = _plane_hits(c2w[reference], pixels)
    rays = _pixel_rays(c2w[reference], pixels)
    offsets_cm = rng.choice([-2.0, -1.2, 1.0, 2.5], len(pixels))
    return c2w, images, reference, truth, truth + rays * offsets_cm[:, None]


def _no_occluders(count: int):
    return [np.full((HEIGHT, WIDTH), np.inf, np.float32) for _ in range(count)]


def test_points_off_the_surface_come_back_to_it(plane_views):
    c2w, images, reference, truth, perturbed = plane_views
    neighbours = neighbour_frames(c2w, reference, count=8, max_angle_deg=60)
    refined = refine_points_along_rays(
        perturbed, reference, c2w, np.tile(INTRINSICS, (len(c2w), 1)), images.__getitem__,
        _no_occluders(len(c2w)), 1, neighbours, search=3.0, step=0.1,
    )
    before = np.linalg.norm(perturbed - truth, axis=1)
    after = np.linalg.norm(refined - truth, axis=1)
    assert before.min() > 0.9
    assert np.median(after) < 0.15 and (after < 0.5).mean() > 0.95


def test_neighbours_that_something_hides_are_left_out(plane_views):
    """Three of eight neighbours show something else where the plane should be, and say so with
    a nearer rendered surface: their photos must not pull points away."""
    c2w, images, reference, truth, perturbed = plane_views
    neighbours = neighbour_frames(c2w, reference, count=8, max_angle_deg=60)
    occluded = neighbours[:3]
    rng = np.random.default_rng(2)
    photos = list(images)
    depths = _no_occluders(len(c2w))
    for j in occluded:
        photos[j] = rng.integers(0, 256, images[j].shape).astype(np.uint8)
        depths[j] = np.full((HEIGHT, WIDTH), 10.0, np.float32)
    refined = refine_frames(
        [perturbed if k == reference else np.zeros((0, 3)) for k in range(len(c2w))],
        c2w, np.tile(INTRINSICS, (len(c2w), 1)), photos.__getitem__, depths, 1,
        DepthRefinement(search=3.0, step=0.1, neighbour_count=8),
    )[reference]
    assert (np.linalg.norm(refined - truth, axis=1) < 0.5).mean() > 0.95


def test_points_that_every_neighbour_has_hidden_stay_put(plane_views):
    c2w, images, reference, _, perturbed = plane_views
    depths = [np.full((HEIGHT, WIDTH), 10.0, np.float32) for _ in range(len(c2w))]
    refined = refine_points_along_rays(
        perturbed, reference, c2w, np.tile(INTRINSICS, (len(c2w), 1)), images.__getitem__, depths, 1,
        neighbour_frames(c2w, reference, count=8, max_angle_deg=60), search=3.0, step=0.1,
    )
    np.testing.assert_array_equal(refined, perturbed)


def test_neighbour_frames_are_nearest_in_direction_and_not_the_frame_itself():
    c2w = _cameras([0, 2, 10, -15, 30, 120, 180])
    assert neighbour_frames(c2w, 0, count=2, max_angle_deg=60) == [2, 3]
    assert neighbour_frames(c2w, 0, count=10, max_angle_deg=60) == [2, 3, 4]


def test_bad_search_settings_are_refused(plane_views):
    c2w, images, reference, _, perturbed = plane_views
    with pytest.raises(ValueError, match="positive"):
        refine_points_along_rays(
            perturbed, reference, c2w, np.tile(INTRINSICS, (len(c2w), 1)), images.__getitem__,
            _no_occluders(len(c2w)), 1, [3, 5], search=3.0, step=0.0,
        )
    with pytest.raises(ValueError, match="min_gain"):
        refine_points_along_rays(
            perturbed, reference, c2w, np.tile(INTRINSICS, (len(c2w), 1)), images.__getitem__,
            _no_occluders(len(c2w)), 1, [3, 5], search=3.0, step=0.1, min_gain=1.0,
        )


def test_min_gain_keeps_points_on_the_surface_and_still_moves_wrong_ones(plane_views):
    """With min_gain, a point moves only for a clearly better photo match: nearly all true points stay
    exactly where they are (without it, many step to a neighbouring candidate), points centimetres off
    still come back."""
    c2w, images, reference, truth, perturbed = plane_views
    arguments = (
        reference, c2w, np.tile(INTRINSICS, (len(c2w), 1)), images.__getitem__, _no_occluders(len(c2w)), 1,
        neighbour_frames(c2w, reference, count=8, max_angle_deg=60),
    )
    stayed = {
        gain: (refine_points_along_rays(truth, *arguments, search=3.0, step=0.1, min_gain=gain) == truth).all(axis=1).mean()
        for gain in (0.0, 0.3)
    }
    assert stayed[0.3] > 0.98 and stayed[0.0] < 0.9, stayed
    refined = refine_points_along_rays(perturbed, *arguments, search=3.0, step=0.1, min_gain=0.3)
    assert (np.linalg.norm(refined - truth, axis=1) < 0.5).mean() >= 0.9

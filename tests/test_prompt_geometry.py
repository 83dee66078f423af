"""Click geometry of the viewer panel against a generated scene's real cameras and nerfstudio's rays.

The dataset cameras go through nerfstudio's own dataparser (normalisation to the training
frame) and its own ray generation; the panel's functions must invert them exactly.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from nerfstudio.data.dataparsers.nerfstudio_dataparser import NerfstudioDataParserConfig

from ipens_plugin.geometry.frames import dataset_to_training_points, training_to_dataset_points
from ipens_plugin.surface.views import FieldViews
from ipens_plugin.prompting.editor import PromptEditor
from ipens_plugin.geometry.cameras import nearest_camera, pixel_in_image, point_on_ray, project_points, vertical_fov
from ipens_plugin.viewer.viser_poses import c2w_from_viser_pose, viser_pose_from_c2w
from ipens_plugin.formats.prompts import PromptError, load_prompts, save_prompts
from ipens_plugin.synth import generate_scene


@pytest.fixture(scope="module")
def scene(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("scene") / "rice"
    generate_scene(root, "rice", 0, 12, 128, 96)
    return root


@pytest.fixture(scope="module")
def views(scene: Path) -> FieldViews:
    """The dataset's cameras in the training frame, normalised by nerfstudio's own dataparser."""
    outputs = NerfstudioDataParserConfig(data=scene).setup().get_dataparser_outputs("train")
    assert float(outputs.dataparser_scale) != 1.0
    return FieldViews(None, scene, outputs.dataparser_transform, outputs.dataparser_scale)


def test_click_ray_round_trips_to_the_pixel_it_was_cast_through(views: FieldViews) -> None:
    """nerfstudio ray through (x, y) of frame k, a depth, dataset frame, projection -> (x, y) again."""
    rng = np.random.default_rng(0)
    frames = views.frames
    for k in (0, 5, 11):
        width, height = frames.sizes_wh[k]
        pixels = np.stack([rng.uniform(0, width, 20), rng.uniform(0, height, 20)], axis=1)
        coords = torch.tensor(pixels[:, ::-1].copy(), dtype=torch.float32)
        bundle = views.cameras[k : k + 1].generate_rays(camera_indices=0, coords=coords)
        depths = rng.uniform(0.2, 2.0, 20)
        points_training = np.stack(
            [point_on_ray(o, d * 3.0, t) for o, d, t in zip(bundle.origins.numpy(), bundle.directions.numpy(), depths)]
        )
        points_dataset = training_to_dataset_points(
            torch.from_numpy(points_training), views.transform_3x4, views.scale
        ).numpy()
        projected, axis_depth = project_points(points_dataset, frames.c2w[k], frames.intrinsics[k])
        np.testing.assert_allclose(projected, pixels, atol=2e-3)
        assert (axis_depth > 0).all()
        assert all(pixel_in_image(p, frames.sizes_wh[k]) for p in projected)


def test_integer_pixel_centres_follow_nerfstudio(views: FieldViews) -> None:
    """The default ray of pixel (i, j) passes through (i + 0.5, j + 0.5), so int(x) finds the pixel again."""
    frames = views.frames
    bundle = views.cameras[3:4].generate_rays(camera_indices=0, keep_shape=True)
    rows, cols = np.array([0, 10, 95]), np.array([0, 64, 127])
    points = bundle.origins[rows, cols] + 1.3 * bundle.directions[rows, cols]
    dataset = training_to_dataset_points(points.double(), views.transform_3x4, views.scale).numpy()
    projected, _ = project_points(dataset, frames.c2w[3], frames.intrinsics[3])
    np.testing.assert_allclose(projected, np.stack([cols + 0.5, rows + 0.5], axis=1), atol=2e-3)


def test_points_behind_or_beside_the_camera_are_caught(views: FieldViews) -> None:
    frames = views.frames
    c2w = frames.c2w[0]
    behind = c2w[:3, 3] + 5.0 * c2w[:3, 2]  # OpenGL cameras look down -z
    _, depth = project_points(behind[None], c2w, frames.intrinsics[0])
    assert depth[0] < 0
    beside = c2w[:3, 3] - 5.0 * c2w[:3, 2] + 50.0 * c2w[:3, 0]
    pixel, depth = project_points(beside[None], c2w, frames.intrinsics[0])
    assert depth[0] > 0 and not pixel_in_image(pixel[0], frames.sizes_wh[0])


def test_nearest_camera_snaps_a_nudged_view_back(views: FieldViews) -> None:
    cameras = views.cameras.camera_to_worlds.numpy()
    rng = np.random.default_rng(1)
    for k in range(len(cameras)):
        nudged = cameras[k].copy()
        nudged[:, 3] += rng.normal(0, 0.02, 3)
        angle = 0.05
        spin = np.array([[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0], [0, 0, 1]])
        nudged[:, :3] = spin @ nudged[:, :3]
        assert nearest_camera(nudged, cameras) == k


def test_nearest_camera_weighs_direction(views: FieldViews) -> None:
    """Standing at camera 0 but looking the other way is not camera 0 when another camera looks that way."""
    cameras = views.cameras.camera_to_worlds.numpy()
    turned = cameras[0].copy()
    turned[:, :3] = cameras[6][:, :3]
    assert nearest_camera(turned, cameras, angle_weight=10.0) == 6
    assert nearest_camera(turned, cameras, angle_weight=0.0) == 0


def test_viser_pose_matches_nerfstudio_viewer_convention(views: FieldViews) -> None:
    """What the panel sends to viser comes back through the formula of nerfstudio's get_camera_state."""
    for c2w in views.cameras.camera_to_worlds.numpy()[:4]:
        wxyz, position = viser_pose_from_c2w(c2w)
        np.testing.assert_allclose(c2w_from_viser_pose(wxyz, position), c2w, atol=1e-6)
        # the viser (OpenCV) camera looks down its +z: the same direction as OpenGL -z
        import viser.transforms as vtf

        look = vtf.SO3(wxyz).as_matrix()[:, 2]
        np.testing.assert_allclose(look, -c2w[:3, 2], atol=1e-6)


def test_vertical_fov(views: FieldViews) -> None:
    fx, fy, cx, cy = views.frames.intrinsics[0]
    fov = vertical_fov(fy, views.frames.sizes_wh[0][1])
    assert np.tan(fov / 2) * fy == pytest.approx(views.frames.sizes_wh[0][1] / 2)


def test_dataset_and_training_frames_agree(views: FieldViews) -> None:
    """Sanity of the fixture: the dataparser really moves and scales the scene."""
    centres = torch.from_numpy(views.frames.c2w[:, :3, 3])
    moved = dataset_to_training_points(centres, views.transform_3x4, views.scale)
    np.testing.assert_allclose(moved.numpy(), views.cameras.camera_to_worlds[:, :, 3].numpy(), atol=1e-4)


def test_editor_builds_the_prompts_file(scene: Path, views: FieldViews, tmp_path: Path) -> None:
    frames = views.frames
    original = load_prompts(scene / "prompts.json", frames.file_paths, frames.sizes_wh)
    editor = PromptEditor.from_prompt_set(original)
    again = editor.validated(frames.file_paths, frames.sizes_wh)
    assert again.ids == original.ids and again.key_frames() == original.key_frames()
    for a, b in zip(again.targets, original.targets):
        assert a.label == b.label
        for pa, pb in zip(sorted(a.prompts, key=lambda p: p.frame_index), sorted(b.prompts, key=lambda p: p.frame_index)):
            np.testing.assert_allclose(pa.points_px, pb.points_px)
            np.testing.assert_array_equal(pa.point_labels, pb.point_labels)

    fresh = PromptEditor()
    with pytest.raises(ValueError, match="add a target"):
        fresh.add_click(0, (10, 10), True)
    leaf = fresh.add_target("leaf")
    fresh.add_click(2, (10.5, 20.25), True)
    fresh.add_click(2, (30, 40), False)
    custom = fresh.add_target("awn")
    assert (leaf, custom) == (1, 2) and fresh.active_id == custom
    fresh.add_click(7, (5, 5), False)
    with pytest.raises(PromptError, match="target 2.*at least one positive"):
        fresh.validated(frames.file_paths, frames.sizes_wh)
    fresh.add_click(7, (6, 6), True)
    fresh.add_click(2, (200, 5), True)  # outside the 128x96 frame
    with pytest.raises(PromptError, match="outside"):
        fresh.validated(frames.file_paths, frames.sizes_wh)
    index = [k for k, c in fresh.clicks_of(custom) if c.pixel == (200.0, 5.0)][0]
    fresh.remove_click(index)
    fresh.set_active(leaf)
    fresh.add_click(9, (64, 48), True)  # a rear frame of the same target
    prompts = fresh.validated(frames.file_paths, frames.sizes_wh)
    assert [t.label for t in prompts.targets] == ["leaf", "awn"]
    assert [p.frame_index for p in prompts.targets[0].prompts] == [2, 9]
    np.testing.assert_array_equal(prompts.targets[0].prompts[0].point_labels, [1, 0])
    path = tmp_path / "prompts.json"
    save_prompts(path, prompts)
    loaded = load_prompts(path, frames.file_paths, frames.sizes_wh)
    np.testing.assert_allclose(loaded.targets[0].prompts[0].points_px, [[10.5, 20.25], [30, 40]])
    fresh.remove_target(leaf)
    assert fresh.validated(frames.file_paths, frames.sizes_wh).ids == [custom]

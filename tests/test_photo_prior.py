"""The photo prior's colour agreement on a rendered toy scene, and its lattice's axis order."""

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from ipens_plugin.fields.photo_prior import box_lattice, colour_agreement, prior_log_density
from ipens_plugin.geometry.cameras import project_points
from ipens_plugin.synth.scene import look_at

WIDTH, HEIGHT, FOCAL = 96, 72, 80.0
ORGAN_RGB = (0.2, 0.7, 0.3)


def orbit_views(n_views: int = 16, radius: float = 2.0):
    """Cameras on a circle around the origin; each image random noise with a small green ball at the origin
    painted over it (the ball's pixels found with the repository's own projection)."""
    rng = np.random.default_rng(0)
    angles = 2 * np.pi * np.arange(n_views) / n_views
    poses = np.stack([look_at(np.array([radius * np.cos(a), radius * np.sin(a), 0.3]), np.zeros(3)) for a in angles])
    intrinsics = np.tile([FOCAL, FOCAL, WIDTH / 2, HEIGHT / 2], (n_views, 1))
    ball = rng.normal(size=(4000, 3))
    ball = 0.06 * ball / np.linalg.norm(ball, axis=1, keepdims=True) * rng.random((4000, 1)) ** (1 / 3)
    images = rng.random((n_views, HEIGHT, WIDTH, 3))
    for k in range(n_views):
        pixels, _ = project_points(ball, poses[k], intrinsics[k])
        x, y = pixels[:, 0].astype(int), pixels[:, 1].astype(int)
        images[k, y, x] = ORGAN_RGB
    as_tensor = lambda a: torch.as_tensor(a, dtype=torch.float32)  # noqa: E731
    return as_tensor(poses[:, :3, :4]), as_tensor(intrinsics), as_tensor(images)


def test_views_agree_on_an_object_and_not_on_empty_space():
    poses, intrinsics, images = orbit_views()
    points = torch.tensor([[0.0, 0.0, 0.0], [0.02, -0.02, 0.01], [0.35, 0.2, 0.1], [-0.3, 0.25, -0.2],
                           [0.0, 0.0, 50.0]])
    share = colour_agreement(points, poses, intrinsics, images, tolerance=0.06, chunk=2)
    assert share[0] > 0.9 and share[1] > 0.9
    assert share[2] < 0.3 and share[3] < 0.3
    assert share[4] == 0.0  # above every camera's view: seen by none


def test_agreement_ignores_views_where_the_object_is_hidden():
    poses, intrinsics, images = orbit_views()
    images[:5] = torch.rand(5, HEIGHT, WIDTH, 3, generator=torch.Generator().manual_seed(1))
    share = colour_agreement(torch.zeros(1, 3), poses, intrinsics, images)
    assert 0.6 < share[0] < 0.75  # 11 of 16 views still show it; the median is theirs


def test_lattice_is_read_back_by_grid_sample_at_its_positions():
    aabb = torch.tensor([[-1.0, 0.0, 2.0], [3.0, 1.0, 2.5]])
    lattice = box_lattice(aabb, 9)
    values = lattice @ torch.tensor([1.0, -2.0, 3.0])
    grid = values[None, None]
    probe = aabb[0] + (aabb[1] - aabb[0]) * torch.rand(50, 3, generator=torch.Generator().manual_seed(2))
    unit = (probe - aabb[0]) / (aabb[1] - aabb[0]) * 2 - 1
    read = F.grid_sample(grid, unit.view(1, -1, 1, 1, 3), align_corners=True).view(-1)
    torch.testing.assert_close(read, probe @ torch.tensor([1.0, -2.0, 3.0]), atol=1e-4, rtol=1e-4)


def test_prior_rises_with_the_share_between_its_bounds():
    offset = prior_log_density(torch.tensor([0.0, 0.2, 0.325, 0.45, 0.9]), strength=6.0)
    torch.testing.assert_close(offset, torch.tensor([0.0, 0.0, 3.0, 6.0, 6.0]))


def test_a_fresh_ipens_lite_field_starts_dense_on_the_plant_and_not_in_empty_space(tmp_path):
    """The pipeline's glue on a generated scene: its training images and cameras (nerfstudio's frame) give
    offsets on the true organ surfaces well above those of empty space in the box."""
    from scipy.spatial import cKDTree

    from ipens_plugin.method_configs.ipens_methods import ipens_lite_trainer_config
    from ipens_plugin.synth import generate_scene
    from ipens_plugin.synth.generate import read_surface_ply

    scene = generate_scene(tmp_path / "scene", "wheat", seed=0, frames=24, width=160, height=120)
    config = ipens_lite_trainer_config()
    config.pipeline.datamanager.data = scene
    config.pipeline.model.photo_prior_log_density = 6.0
    pipeline = config.pipeline.setup(device="cpu", test_mode="val")
    encoding = pipeline.model.field.encoding
    assert float(encoding.density_grid.abs().max()) == 0.0
    pipeline.start_field_from_photos()
    outputs = pipeline.datamanager.train_dataparser_outputs
    points, _, instance = read_surface_ply(scene / "gt" / "surface.ply")
    transform = outputs.dataparser_transform.numpy()
    train_frame = (points @ transform[:, :3].T + transform[:, 3]) * outputs.dataparser_scale
    lo, hi = encoding.object_aabb.numpy()

    def offset(at: np.ndarray) -> np.ndarray:
        unit = torch.as_tensor((at - lo) / (hi - lo) * 2 - 1, dtype=torch.float32)
        with torch.no_grad():
            return encoding._density_offset(unit)[:, 0].numpy()

    organs = train_frame[instance > 0][::10]
    probe = lo + (hi - lo) * np.random.default_rng(0).random((20000, 3))
    clearance = cKDTree(train_frame).query(probe)[0] / outputs.dataparser_scale
    empty = probe[clearance > 3.0]  # cm from any surface of the scene
    on_organs, in_empty_space = np.median(offset(organs)), np.median(offset(empty))
    assert on_organs > 1.0 and on_organs > 5 * in_empty_space  # 1.8 and 0.2 when written
    for proposal in pipeline.model.proposal_networks:
        assert float(proposal.encoding.density_grid.max()) > 3.0


def test_a_field_without_density_grids_refuses_the_prior_with_a_clear_error(tmp_path):
    from ipens_plugin.method_configs.ipens_methods import ipens_lite_trainer_config
    from ipens_plugin.synth import generate_scene

    scene = generate_scene(tmp_path / "scene", "rice", seed=0, frames=6, width=64, height=48)
    config = ipens_lite_trainer_config()
    config.pipeline.datamanager.data = scene
    config.pipeline.model.photo_prior_log_density = 6.0
    config.pipeline.model.plane_density_grid_resolution = 0
    config.pipeline.model.proposal_density_grid_resolution = 0
    pipeline = config.pipeline.setup(device="cpu", test_mode="val")
    with pytest.raises(ValueError, match="log-density grids"):
        pipeline.start_field_from_photos()

"""Error-guided pixel sampling: the map follows the errors and the sampler draws where they are."""

import torch

from ipens_plugin.error_sampling import ErrorGuidedPixelSamplerConfig, ErrorMap
from ipens_plugin.target_sampling import TargetPixels


def test_error_map_draws_where_the_error_is():
    error_map = ErrorMap(num_images=3, height_px=40, width_px=60, tile_px=4)
    error_map.errors.fill_(1e-4)
    ys, xs = torch.meshgrid(torch.arange(8, 12), torch.arange(20, 28), indexing="ij")
    hot = torch.stack([torch.full_like(ys, 2), ys, xs], dim=-1).reshape(-1, 3)
    for _ in range(20):
        error_map.update(hot, torch.ones(len(hot)))
    drawn = error_map.sample(2000, generator=torch.Generator().manual_seed(0))
    in_hot = (drawn[:, 0] == 2) & (drawn[:, 1] >= 8) & (drawn[:, 1] < 12) & (drawn[:, 2] >= 20) & (drawn[:, 2] < 28)
    assert in_hot.float().mean() > 0.95
    assert drawn[:, 1].max() < 40 and drawn[:, 2].max() < 60


def test_error_map_forgets_errors_that_went_away():
    error_map = ErrorMap(num_images=1, height_px=8, width_px=8, tile_px=4, momentum=0.5)
    pixel = torch.tensor([[0, 1, 1]])
    for _ in range(10):
        error_map.update(pixel, torch.zeros(1))
    assert float(error_map.errors[0, 0, 0]) < 1e-2
    assert float(error_map.errors[0, 1, 1]) == 1.0  # untouched tiles keep their prior


def _image_batch(order):
    images = torch.zeros(len(order), 16, 24, 3)
    return {"image": images, "image_idx": torch.tensor(order)}


def test_sampler_maps_camera_indices_through_the_shuffled_cache():
    sampler = ErrorGuidedPixelSamplerConfig(error_fraction=1.0, tile_px=4).setup(num_rays_per_batch=512)
    batch = _image_batch([2, 0, 3, 1])  # nerfstudio caches images in shuffled order
    sampler.sample(batch)
    sampler.error_map.errors.fill_(1e-6)
    ys, xs = torch.meshgrid(torch.arange(16), torch.arange(24), indexing="ij")
    camera_3 = torch.stack([torch.full_like(ys, 3), ys, xs], dim=-1).reshape(-1, 3)
    for _ in range(10):
        sampler.record_errors(camera_3, torch.ones(len(camera_3)))
    drawn = sampler.sample(batch)["indices"]
    assert (drawn[:, 0] == 3).float().mean() > 0.95  # camera indices, as nerfstudio's ray generator wants


def test_half_the_batch_stays_uniform():
    sampler = ErrorGuidedPixelSamplerConfig(error_fraction=0.5).setup(num_rays_per_batch=1000)
    batch = _image_batch([0, 1])
    sampler.sample(batch)
    sampler.error_map.errors.fill_(1e-6)
    sampler.error_map.errors[0, 0, 0] = 1.0
    drawn = sampler.sample(batch)["indices"]
    assert len(drawn) == 1000
    in_tile = (drawn[:, 0] == 0) & (drawn[:, 1] < 4) & (drawn[:, 2] < 4)
    assert 0.45 < in_tile.float().mean() < 0.6
    assert (drawn[:, 0] == 1).float().mean() > 0.15


def test_images_of_different_sizes_are_sampled_uniformly():
    sampler = ErrorGuidedPixelSamplerConfig(error_fraction=1.0).setup(num_rays_per_batch=400)
    batch = {"image": [torch.zeros(16, 24, 3), torch.zeros(8, 10, 3)], "image_idx": torch.tensor([1, 0])}
    drawn = sampler.sample(batch)["indices"]
    assert sampler.error_map is None
    small = drawn[drawn[:, 0] == 0]
    assert len(small) > 0 and small[:, 1].max() < 8 and small[:, 2].max() < 10
    sampler.record_errors(drawn, torch.ones(len(drawn)))  # nothing to record into, and no error


def _two_targets(num_images=3, height=40, width=60):
    """Channel maps: target 1 a 2x2 speck on image 1, target 2 a large block on every image, a frame without masks."""
    maps = torch.zeros(num_images, height, width, dtype=torch.int16)
    maps[1, 10:12, 30:32] = 1
    maps[:, 20:40, 0:40] = 2
    maps[2] = -1
    return maps


def test_target_pixels_give_a_speck_as_many_rays_as_a_block():
    maps = _two_targets()
    drawn = TargetPixels(maps, dilation_px=1).sample(4000, generator=torch.Generator().manual_seed(0))
    near_speck = (drawn[:, 0] == 1) & (drawn[:, 1] >= 9) & (drawn[:, 1] <= 12) & (drawn[:, 2] >= 29) & (drawn[:, 2] <= 32)
    assert 0.45 < near_speck.float().mean() < 0.55  # 4 px (16 with the dilation) against 2 400 px
    in_block = (drawn[:, 1] >= 19) & (drawn[:, 2] <= 40)
    assert bool((near_speck | in_block).all())
    assert not bool((drawn[:, 0] == 2).any())  # a frame without masks gives none


def test_sampler_draws_its_target_share_on_the_masks_through_the_shuffled_cache():
    sampler = ErrorGuidedPixelSamplerConfig(error_fraction=0.0, target_fraction=0.5, target_dilation_px=0).setup(
        num_rays_per_batch=2000)
    batch = {"image": torch.zeros(3, 40, 60, 3), "image_idx": torch.tensor([2, 0, 1])}
    maps = _two_targets()
    sampler.sample(batch)
    sampler.set_target_masks(maps)
    drawn = sampler.sample(batch)["indices"]
    assert len(drawn) == 2000
    on_speck = (drawn[:, 0] == 1) & (drawn[:, 1] >= 10) & (drawn[:, 1] < 12) & (drawn[:, 2] >= 30) & (drawn[:, 2] < 32)
    assert 0.2 < on_speck.float().mean() < 0.3  # half the batch on the targets, half of that on the speck
    sampler.set_target_masks(None)
    drawn = sampler.sample(batch)["indices"]
    on_speck = (drawn[:, 0] == 1) & (drawn[:, 1] >= 10) & (drawn[:, 1] < 12) & (drawn[:, 2] >= 30) & (drawn[:, 2] < 32)
    assert on_speck.float().mean() < 0.01

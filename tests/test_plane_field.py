"""The plane field's CPU shortcuts compute what they replace, values and gradients.

Each reference is an independent path: nerfstudio's own `TriplaneEncoding` and
`SceneContraction`, and direct `grid_sample` calls of the planes and the density grid.
"""

from __future__ import annotations

import os
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from nerfstudio.field_components.encodings import TriplaneEncoding
from nerfstudio.field_components.spatial_distortions import SceneContraction

from ipens_plugin.fields import cpu_lookup
from ipens_plugin.fields.plane_field import LInfContraction, MultiPlaneEncoding, SceneAndObjectEncoding


def _points(count: int, scale: float = 1.0, seed: int = 0) -> torch.Tensor:
    generator = torch.Generator().manual_seed(seed)
    return (torch.rand(count, 3, generator=generator) * 2 - 1) * scale


def _grid_sample_product(planes: torch.Tensor, positions: torch.Tensor, padding_mode: str) -> torch.Tensor:
    """[P, C]: the three planes read one by one with grid_sample and multiplied with prod."""
    coords = torch.stack([positions[:, [0, 1]], positions[:, [0, 2]], positions[:, [1, 2]]])[:, :, None, :]
    sampled = F.grid_sample(planes, coords, mode="bilinear", padding_mode=padding_mode, align_corners=True)[..., 0]
    return torch.prod(sampled, dim=0).T


def test_plane_encoding_matches_nerfstudio_triplane_per_resolution() -> None:
    encoding = MultiPlaneEncoding((8, 16), channels=6)
    positions = _points(500, 0.98)
    assert cpu_lookup.applies(encoding.planes[0], positions)
    references = []
    for planes in encoding.planes:
        triplane = TriplaneEncoding(resolution=planes.shape[-1], num_components=6, reduce="product")
        triplane.plane_coef.data.copy_(planes.detach())
        references.append(triplane(positions))  # it hands [-1, 1] coordinates to grid_sample as they are
    torch.testing.assert_close(encoding(positions), torch.cat(references, dim=-1), rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("padding_mode", ["border", "zeros"])
def test_plane_encoding_gradient_matches_grid_sample(padding_mode: str) -> None:
    """Points beyond [-1, 1] read the edge (border, the scene planes) or nothing (zeros, the box planes)."""
    encoding = MultiPlaneEncoding((8, 17), channels=4, padding_mode=padding_mode)
    positions = _points(300, 1.3)
    weights = torch.randn(300, encoding.out_dim, generator=torch.Generator().manual_seed(1))
    features = encoding(positions)
    (features * weights).sum().backward()
    planes = [p.detach().clone().requires_grad_(True) for p in encoding.planes]
    reference = torch.cat([_grid_sample_product(p, positions, padding_mode) for p in planes], dim=-1)
    (reference * weights).sum().backward()
    torch.testing.assert_close(features, reference.detach(), rtol=1e-5, atol=1e-6)
    assert (features == 0).any() == (padding_mode == "zeros")
    for ours, theirs in zip(encoding.planes, planes):
        torch.testing.assert_close(ours.grad, theirs.grad, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("padding_mode", ["border", "zeros"])
def test_renders_read_the_planes_without_keeping_a_backward_and_get_the_same_features(padding_mode: str) -> None:
    """Under no_grad (renders, lifting) the values-only kernel runs: grid_sample's features, no graph."""
    encoding = MultiPlaneEncoding((8, 17, 32), channels=4, padding_mode=padding_mode)
    positions = _points(700, 1.2, seed=4)
    with torch.no_grad():
        features = encoding(positions)
        reference = torch.cat([_grid_sample_product(p, positions, padding_mode) for p in encoding.planes], dim=-1)
    assert not features.requires_grad and features.grad_fn is None
    torch.testing.assert_close(features, reference, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(features, encoding(positions).detach(), rtol=1e-6, atol=1e-7)  # the training kernel


def test_positions_that_need_gradients_take_grid_sample() -> None:
    """With pose refinement the positions need gradients, which the CPU kernel does not give: same features."""
    encoding = MultiPlaneEncoding((8,), channels=4)
    positions = _points(200, 0.9).requires_grad_(True)
    assert not cpu_lookup.applies(encoding.planes[0], positions)
    features = encoding(positions)
    features.sum().backward()
    assert positions.grad is not None and positions.grad.abs().sum() > 0
    torch.testing.assert_close(features.detach(), encoding(positions.detach()), rtol=1e-5, atol=1e-6)


def test_planes_load_from_a_contiguous_checkpoint_and_stay_channels_last() -> None:
    """Fields trained before the planes were stored channels last load unchanged."""
    encoding = MultiPlaneEncoding((8,), channels=4)
    saved = {name: value.contiguous() for name, value in encoding.state_dict().items()}
    saved["planes.0"] = torch.rand_like(saved["planes.0"])
    encoding.load_state_dict(saved)
    assert encoding.planes[0].is_contiguous(memory_format=torch.channels_last)
    positions = _points(100, 0.9)
    torch.testing.assert_close(encoding(positions), _grid_sample_product(saved["planes.0"], positions, "border"))
    contiguous = cpu_lookup.triplane_products([(saved["planes.0"], positions, True)])  # a copy, same values
    torch.testing.assert_close(contiguous, encoding(positions))


def test_linf_contraction_matches_nerfstudio() -> None:
    positions = _points(1000, 5.0).requires_grad_(True)
    reference_positions = positions.detach().clone().requires_grad_(True)
    ours = LInfContraction()(positions)
    reference = SceneContraction(order=float("inf"))(reference_positions)
    torch.testing.assert_close(ours, reference)
    ours.square().sum().backward()
    reference.square().sum().backward()
    torch.testing.assert_close(positions.grad, reference_positions.grad)


def test_trilinear_matches_grid_sample_on_a_box_grid() -> None:
    """Depth, height and width differ, so a swapped axis shows; points outside read 0."""
    grid = torch.randn(1, 1, 5, 7, 9, generator=torch.Generator().manual_seed(2)).requires_grad_(True)
    positions = _points(400, 1.8)
    weights = torch.randn(400, 1, generator=torch.Generator().manual_seed(3))
    ours = cpu_lookup.trilinear(grid, positions)
    (ours * weights).sum().backward()
    reference_grid = grid.detach().clone().requires_grad_(True)
    reference = F.grid_sample(reference_grid, positions.view(1, -1, 1, 1, 3), mode="bilinear", padding_mode="zeros",
                              align_corners=True).view(-1, 1)
    (reference * weights).sum().backward()
    torch.testing.assert_close(ours, reference.detach(), rtol=1e-5, atol=1e-6)
    assert (ours == 0).any()
    torch.testing.assert_close(grid.grad, reference_grid.grad, rtol=1e-5, atol=1e-6)


def test_grid_gradient_split_by_slices_has_the_bits_of_one_thread() -> None:
    """The grid's backward gives each thread its own z slices; every voxel still adds its points in point order."""
    grid = torch.zeros(1, 1, 12, 7, 9)
    positions = _points(5000, 1.2, seed=7)
    positions[:, 2] = positions[:, 2].abs() * 0.8 - 0.7  # crowded low, as a plant's samples are
    grad_out = torch.randn(5000, generator=torch.Generator().manual_seed(8)).numpy()
    values, texels, weights = torch.empty(5000), torch.empty(5000, 3, 2, dtype=torch.int32), torch.empty(5000, 3, 2)
    cpu_lookup._trilinear_forward(positions.numpy(), grid[0, 0].numpy(), values.numpy(), texels.numpy(),
                                  weights.numpy())
    one = np.zeros((12, 7, 9), np.float32)
    cpu_lookup._trilinear_backward(grad_out, texels.numpy(), weights.numpy(), np.array([0, 12]), one)
    bounds = cpu_lookup.z_bounds(texels[:, 2, 0].numpy(), 12, 3)
    assert bounds[0] == 0 and bounds[-1] == 12 and np.all(np.diff(bounds) > 0)
    lower = np.bincount(texels[:, 2, 0].numpy(), minlength=12)
    assert max(lower[a:b].sum() for a, b in zip(bounds[:-1], bounds[1:])) < 0.5 * 5000  # balanced, not equal slices
    split = np.zeros_like(one)
    cpu_lookup._trilinear_backward(grad_out, texels.numpy(), weights.numpy(), bounds, split)
    assert np.array_equal(one, split) and np.count_nonzero(one) > 100


def test_density_offset_is_the_box_grid_read_at_box_coordinates() -> None:
    box = torch.tensor([[0.0, -1.0, 2.0], [2.0, 3.0, 3.0]])
    encoding = SceneAndObjectEncoding((8,), (), channels=2, object_aabb=box, density_grid_resolution=6)
    with torch.no_grad():
        encoding.density_grid.normal_(generator=torch.Generator().manual_seed(4))
    positions = box[0] + (box[1] - box[0]) * (_points(300, 1.1) + 1) / 2
    _, offset = encoding(positions)
    in_box = (positions - box[0]) / (box[1] - box[0]) * 2 - 1
    direct = F.grid_sample(encoding.density_grid.detach(), in_box.view(1, -1, 1, 1, 3), mode="bilinear",
                           padding_mode="zeros", align_corners=True)
    torch.testing.assert_close(offset.detach(), direct.view(-1, 1), rtol=1e-5, atol=1e-6)


def test_scene_and_box_planes_read_in_one_call_match_grid_sample() -> None:
    """The CPU path writes the scene's and the box's lookups side by side in one tensor and reads the gradient's
    columns in place; the grid_sample path (positions that need gradients) reads and concatenates them one by one."""
    box = torch.tensor([[-0.5, -0.4, -0.3], [0.5, 0.6, 0.4]])
    encoding = SceneAndObjectEncoding((8, 17), (12,), channels=3, object_aabb=box)
    positions = _points(500, 1.4, seed=5)
    weights = torch.randn(500, 9, generator=torch.Generator().manual_seed(6))

    def features_and_grads(points: torch.Tensor):
        encoding.zero_grad(set_to_none=True)
        features, _ = encoding(points)
        (features * weights).sum().backward()
        return features.detach(), [p.grad.clone() for p in encoding.parameters()]

    ours, our_grads = features_and_grads(positions)
    reference, reference_grads = features_and_grads(positions.clone().requires_grad_(True))
    assert (ours[:, 6:] == 0).any() and (ours[:, 6:] != 0).any()  # points on both sides of the box
    torch.testing.assert_close(ours, reference, rtol=1e-5, atol=1e-6)
    for grad, expected in zip(our_grads, reference_grads):
        torch.testing.assert_close(grad, expected, rtol=1e-4, atol=1e-6)


def test_kernels_compiled_in_the_process_and_loaded_from_the_cache_compute_the_same_bits(tmp_path: Path) -> None:
    """The first process after an install compiles the kernels and later ones load them from numba's cache; both
    must give the same bits, or the first training of a fresh clone differs from every later one (with LLVM's
    FMA contraction on, the in-process JIT and the cached object code rounded differently)."""
    script = (
        "import sys, numpy as np, torch\n"
        "from ipens_plugin.fields import cpu_lookup\n"
        "g = torch.Generator().manual_seed(0)\n"
        "planes = torch.rand(3, 8, 33, 33, generator=g).to(memory_format=torch.channels_last).requires_grad_(True)\n"
        "grid = torch.rand(1, 1, 9, 10, 11, generator=g).requires_grad_(True)\n"
        "xyz = (torch.rand(4000, 3, generator=g) * 2.2 - 1.1).contiguous()\n"
        "out = cpu_lookup.triplane_products([(planes, xyz, True), (planes, xyz, False)])\n"
        "(out * torch.rand(out.shape, generator=g)).sum().backward()\n"
        "density = cpu_lookup.trilinear(grid, xyz)\n"
        "(density * torch.rand(density.shape, generator=g)).sum().backward()\n"
        "with torch.no_grad():\n"
        "    values = cpu_lookup.triplane_products([(planes, xyz, True)])\n"
        "np.savez(sys.argv[1], out=out.detach().numpy(), planes=planes.grad.numpy(), density=density.detach().numpy(),\n"
        "         grid=grid.grad.numpy(), values=values.numpy())\n"
    )
    env = dict(os.environ, NUMBA_CACHE_DIR=str(tmp_path / "numba-cache"))
    runs = []
    for name in ("compiled", "cached"):
        done = subprocess.run([sys.executable, "-c", script, str(tmp_path / f"{name}.npz")], env=env,
                              capture_output=True, text=True, timeout=600)
        assert done.returncode == 0, done.stderr[-2000:]
        runs.append(np.load(tmp_path / f"{name}.npz"))
    assert any((tmp_path / "numba-cache").rglob("*.nbc"))  # the second process did load a cache
    for key in runs[0].files:
        assert np.array_equal(runs[0][key], runs[1][key]), key


def test_kernels_serve_two_threads_at_once() -> None:
    """nerfstudio's viewer renders from its own thread while the trainer steps: both get their own results."""
    encoding = MultiPlaneEncoding((16, 32), channels=8)
    positions = [_points(20000, 1.1, seed=s) for s in (5, 6)]
    expected = [encoding(p).detach() for p in positions]
    results: dict = {}

    def run(index: int) -> None:
        results[index] = [encoding(positions[index]).detach() for _ in range(10)]

    threads = [threading.Thread(target=run, args=(i,)) for i in (0, 1)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    for index in (0, 1):
        assert len(results[index]) == 10
        for features in results[index]:
            torch.testing.assert_close(features, expected[index])


def test_first_kernel_launch_warns_nothing() -> None:
    """A fresh process's first launch picks numba's threading layer without a warning: open3d and pymeshlab
    load a TBB older than numba accepts, and numba, trying TBB first, warned."""
    script = (
        "import open3d, warnings, numba, torch\n"
        "warnings.filterwarnings('error', category=numba.NumbaWarning)\n"
        "from ipens_plugin.fields import cpu_lookup\n"
        "planes = torch.rand(3, 4, 8, 8, requires_grad=True)\n"
        "cpu_lookup.triplane_products([(planes, torch.rand(100, 3) * 2 - 1, True)]).sum().backward()\n"
        "print(numba.threading_layer())\n"
    )
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.strip() in {"omp", "workqueue"}
    assert "NumbaWarning" not in done.stderr

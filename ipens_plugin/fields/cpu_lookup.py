"""CPU kernels for the plane field's two lookups: the product of three bilinear plane reads, and a trilinear grid.

`grid_sample` is the right kernel on a GPU and the one these replace on a CPU, where it was most
of an ipens-lite step: it reads planes channel by channel (NCHW, one cache line per channel and
corner), its backward scatters one channel at a time on one thread per batch entry, and the
product of the three planes is three more passes and their backward. Here one loop per point
reads all channels of a corner at once from channels-last planes, multiplies the three planes
in place and keeps what the backward needs; the backward scatters each plane on its own
thread, so no two threads write the same texel. Measured on 2 cores (AMD EPYC), forward +
backward of 65 536 ray-ordered points, 8 channels: 256^2 planes 33.6 -> 14.4 ms, 64^2
21.8 -> 3.6 ms, 128^2 in-box planes (zeros outside) 23.2 -> 6.0 ms; a whole ipens-lite
step, docs/cpu.md.

Per point, finding the texels costs more than reading them (a plane's four corners and weights: ~11 ns, its
reads ~7 ns on one core of an Intel Xeon), and a stored byte costs about as much as a computed flop on these
memory-starved hosts. So each axis's two texels and weights are found once a point (the xy, xz and yz planes
share their axes) and the backward gets those 24 bytes, not each plane's four corners and weights (96 bytes);
a backward that recomputed them from the coordinates was slower than one that loads them. All lookups of one
set of points write side by side into one output (no `cat`), and each backward reads its columns of the
gradient in place (no contiguous copy). The lookups of an ipens-lite step, each timed alone: forward 48-53 ->
34-39 ms, backward the same within 3 %; whole steps 1.06-1.07x (one process, alternating; docs/cpu.md).

numba compiles the kernels on first use and caches them beside this module (a few seconds,
once per installation). Values match `grid_sample(align_corners=True)` to float rounding
(tests/test_plane_field.py). Gradients flow to the planes and the grid, not to the positions:
`PlaneField` uses these only where positions need none (no pose refinement).
"""

from __future__ import annotations

import threading
from contextlib import contextmanager
from typing import Iterator, Optional, Sequence, Tuple

import numba
import numpy as np
import torch
from torch import Tensor

numba.config.THREADING_LAYER_PRIORITY = ["omp", "workqueue", "tbb"]
"""OpenMP first: tried first, the TBB that other packages install here is older than numba accepts, and numba
warns about it in every process."""
_LAUNCH = threading.Lock()
"""One kernel launch at a time: nerfstudio's viewer renders from its own thread while training runs, and
numba's workqueue layer (where no libgomp is found) cannot run two launches at once."""
_FASTMATH = {"reassoc", "nsz", "arcp", "afn", "nnan", "ninf"}
"""LLVM's fast-math flags but "contract" ("nnan" and "ninf" included: the positions are finite). With "contract",
the kernels numba compiles in a process and the same kernels loaded from its cache fused multiply-adds differently
(outputs 2e-7 apart), so the first training after an install or a change here parted from every later one: on an
Intel Xeon, 18 of a field's 25 tensors differed at step 1000 between a first and a second run, two later runs were
bit-identical, and the README demo's first run printed other IoUs. Without it both agree to the bit (a test runs a
compile and a cache load); the lookups' forward is 4-7 % slower."""


@numba.njit(inline="always")
def _inside(index: int, resolution: int):
    """(index, 1) for a texel in [0, resolution), else (0, 0): texel 0 read with weight 0."""
    if 0 <= index < resolution:
        return index, np.float32(1.0)
    return 0, np.float32(0.0)


@numba.njit(inline="always")
def _axis_texels(u: float, resolution: int, border: bool):
    """The two texels along one axis around u in [-1, 1] (align_corners=True), and their weights.

    border: the coordinate clamps to the edge texels; otherwise texels outside weigh 0. The three planes
    share their axes (xy, xz, yz), so each axis is computed once a point, not twice."""
    last = np.float32(resolution - 1)
    x = (u + np.float32(1.0)) * np.float32(0.5) * last
    if border:
        x = min(max(x, np.float32(0.0)), last)
    fx = np.floor(x)
    w = x - fx
    i0, in0 = _inside(int(fx), resolution)
    i1, in1 = _inside(int(fx) + 1, resolution)
    return i0, i1, (np.float32(1.0) - w) * in0, w * in1


@numba.njit(inline="always")
def _bilinear_read(table, plane: int, channel: int, resolution: int, col0: int, col1: int, row0: int, row1: int,
                   wc0: float, wc1: float, wr0: float, wr1: float):
    """Channel `channel` of plane `plane` of a [3, R*R, C] table, bilinear from its two columns and two rows."""
    r0 = row0 * resolution
    r1 = row1 * resolution
    return (wr0 * (wc0 * table[plane, r0 + col0, channel] + wc1 * table[plane, r0 + col1, channel])
            + wr1 * (wc0 * table[plane, r1 + col0, channel] + wc1 * table[plane, r1 + col1, channel]))


@numba.njit(inline="always")
def _kept_axes(coords, i: int, width: int, height: int, depth: int, border: bool, texels, weights):
    """`_axis_texels` of point i's x (over `width`), y and z, stored in texels, weights [P, 3, 2] for the backward and
    returned as (x0, x1, wx0, wx1, y0, ..., wz1)."""
    x0, x1, wx0, wx1 = _axis_texels(coords[i, 0], width, border)
    y0, y1, wy0, wy1 = _axis_texels(coords[i, 1], height, border)
    z0, z1, wz0, wz1 = _axis_texels(coords[i, 2], depth, border)
    for axis, (t0, t1, w0, w1) in enumerate(((x0, x1, wx0, wx1), (y0, y1, wy0, wy1), (z0, z1, wz0, wz1))):
        texels[i, axis, 0] = t0
        texels[i, axis, 1] = t1
        weights[i, axis, 0] = w0
        weights[i, axis, 1] = w1
    return x0, x1, wx0, wx1, y0, y1, wy0, wy1, z0, z1, wz0, wz1


@numba.njit(parallel=True, fastmath=_FASTMATH, cache=True)
def _triplane_forward(coords, table, resolution, border, out, reads, texels, weights):  # pragma: no cover - numba
    """out[i] = xy * xz * yz plane reads of point i; the reads and each axis's texels and weights kept for the backward.

    coords [P, 3]; table [3, R*R, C] channels last; out [P, C]; reads [P, 3, C]; texels, weights [P, 3, 2] (per
    axis: a third of the corners and weights of the three planes, which share their axes). Plane p reads axes
    (0, 1), (0, 2), (1, 2): the first indexes columns. (`_triplane_values` without the stores is the faster kernel
    where no backward follows.)"""
    channels = table.shape[2]
    for i in numba.prange(coords.shape[0]):
        x0, x1, wx0, wx1, y0, y1, wy0, wy1, z0, z1, wz0, wz1 = _kept_axes(
            coords, i, resolution, resolution, resolution, border, texels, weights)
        for c in range(channels):
            xy = _bilinear_read(table, 0, c, resolution, x0, x1, y0, y1, wx0, wx1, wy0, wy1)
            xz = _bilinear_read(table, 1, c, resolution, x0, x1, z0, z1, wx0, wx1, wz0, wz1)
            yz = _bilinear_read(table, 2, c, resolution, y0, y1, z0, z1, wy0, wy1, wz0, wz1)
            reads[i, 0, c] = xy
            reads[i, 1, c] = xz
            reads[i, 2, c] = yz
            out[i, c] = xy * xz * yz


@numba.njit(parallel=True, fastmath=_FASTMATH, cache=True)
def _triplane_values(coords, table, resolution, border, out):  # pragma: no cover - numba
    """out[i] = xy * xz * yz plane reads of point i, nothing kept: renders and lifting, where no backward follows."""
    channels = table.shape[2]
    for i in numba.prange(coords.shape[0]):
        x0, x1, wx0, wx1 = _axis_texels(coords[i, 0], resolution, border)
        y0, y1, wy0, wy1 = _axis_texels(coords[i, 1], resolution, border)
        z0, z1, wz0, wz1 = _axis_texels(coords[i, 2], resolution, border)
        for c in range(channels):
            out[i, c] = (_bilinear_read(table, 0, c, resolution, x0, x1, y0, y1, wx0, wx1, wy0, wy1)
                         * _bilinear_read(table, 1, c, resolution, x0, x1, z0, z1, wx0, wx1, wz0, wz1)
                         * _bilinear_read(table, 2, c, resolution, y0, y1, z0, z1, wy0, wy1, wz0, wz1))


@numba.njit(inline="always")
def _scatter(grad_table, plane: int, texel: int, weight: float, grad) -> None:
    """grad_table[plane, texel] += weight * grad, all channels in one loop (the one numba vectorises)."""
    for c in range(grad.shape[0]):
        grad_table[plane, texel, c] += weight * grad[c]


@numba.njit(parallel=True, fastmath=_FASTMATH, cache=True)
def _triplane_backward(grad_out, reads, texels, weights, resolution, grad_table):  # pragma: no cover - numba
    """grad_table [3, R*R, C] += the scatter of grad_out [P, C] through the product and the plane reads.

    One task per plane, so no two write the same texel. Finer tasks (channel halves, texel halves)
    balance two threads better but cost more than they gain: a loop over all C channels is the
    one numba vectorises (256^2 planes: 2.6 ms against 3.9-10.5 ms)."""
    channels = grad_out.shape[1]
    for p in numba.prange(3):
        q = 1 if p == 0 else 0
        r = 1 if p == 2 else 2
        a = 0 if p < 2 else 1
        b = 1 if p == 0 else 2
        g = np.empty(channels, np.float32)
        for i in range(grad_out.shape[0]):
            for c in range(channels):
                g[c] = grad_out[i, c] * reads[i, q, c] * reads[i, r, c]
            for j in range(2):
                row = texels[i, b, j] * resolution
                for k in range(2):
                    _scatter(grad_table, p, row + texels[i, a, k], weights[i, b, j] * weights[i, a, k], g)


@numba.njit(parallel=True, fastmath=_FASTMATH, cache=True)
def _trilinear_forward(coords, grid, out, texels, weights):  # pragma: no cover - numba
    """out[i] = trilinear read of grid [D, H, W] at coords[i] = (x->W, y->H, z->D) in [-1, 1], 0 outside; each axis's
    texels and weights [P, 3, 2] kept for the backward."""
    depth, height, width = grid.shape
    for i in numba.prange(coords.shape[0]):
        x0, x1, wx0, wx1, y0, y1, wy0, wy1, z0, z1, wz0, wz1 = _kept_axes(
            coords, i, width, height, depth, False, texels, weights)
        out[i] = (wz0 * (wy0 * (wx0 * grid[z0, y0, x0] + wx1 * grid[z0, y0, x1])
                         + wy1 * (wx0 * grid[z0, y1, x0] + wx1 * grid[z0, y1, x1]))
                  + wz1 * (wy0 * (wx0 * grid[z1, y0, x0] + wx1 * grid[z1, y0, x1])
                           + wy1 * (wx0 * grid[z1, y1, x0] + wx1 * grid[z1, y1, x1])))


@numba.njit(parallel=True, fastmath=_FASTMATH, cache=True)
def _trilinear_backward(grad_out, texels, weights, z_bounds, grad_grid):  # pragma: no cover - numba
    """grad_grid [D, H, W] += the scatter of grad_out [P] to each point's eight corners.

    Task t owns the grid's slices z_bounds[t] <= z < z_bounds[t + 1] and scatters, in point order, only the corners
    that fall in them: no two tasks write one voxel, and each voxel adds its points in the same order however many
    tasks there are, so the gradient is bit-identical to one thread's (a test compares them)."""
    for t in numba.prange(len(z_bounds) - 1):
        z_lo, z_hi = z_bounds[t], z_bounds[t + 1]
        for i in range(grad_out.shape[0]):
            for k in range(2):
                z = texels[i, 2, k]
                if z < z_lo or z >= z_hi:
                    continue
                gz = grad_out[i] * weights[i, 2, k]
                for j in range(2):
                    y = texels[i, 1, j]
                    gy = gz * weights[i, 1, j]
                    grad_grid[z, y, texels[i, 0, 0]] += gy * weights[i, 0, 0]
                    grad_grid[z, y, texels[i, 0, 1]] += gy * weights[i, 0, 1]


def z_bounds(z_texels: np.ndarray, depth: int, tasks: int) -> np.ndarray:
    """Slice bounds [tasks + 1] that give each of `tasks` tasks about as many of the points' lower z texels
    (a plant's samples crowd some heights, so equal slice counts would leave a thread idle)."""
    cumulative = np.cumsum(np.bincount(z_texels, minlength=depth))
    cuts = np.searchsorted(cumulative, len(z_texels) * np.arange(1, tasks) / tasks) + 1
    return np.concatenate([[0], np.minimum(cuts, depth), [depth]]).astype(np.int64)


@contextmanager
def _launch() -> Iterator[None]:
    """One parallel kernel launch at a time (`_LAUNCH`), on as many threads as torch uses."""
    with _LAUNCH:
        numba.set_num_threads(max(1, min(torch.get_num_threads(), numba.config.NUMBA_NUM_THREADS)))
        yield


def _channels_last(planes: Tensor) -> np.ndarray:
    """[3, C, R, R] planes as a [3, R*R, C] array; a view when the planes are stored channels last."""
    three, channels, height, width = planes.shape
    return planes.detach().permute(0, 2, 3, 1).contiguous().view(three, height * width, channels).numpy()


Lookup = Tuple[Tensor, Tensor, bool]
"""One triplane lookup: [3, C, R, R] planes, [P, 3] coordinates in [-1, 1], border padding (else zeros)."""


class _TriplaneProducts(torch.autograd.Function):
    """Several triplane lookups of the same points, written side by side into one [P, sum C] tensor.

    Each kernel writes its columns in place and each backward reads its columns of the incoming gradient
    as they lie: no `cat` in the forward and no contiguous copy of a gradient slice in the backward, which
    together cost ~9 ms of a 150 ms ipens-lite step (2 cores of an Intel Xeon)."""

    @staticmethod
    def forward(ctx, borders: Tuple[bool, ...], coords: Tuple[Tensor, ...], *planes: Tensor) -> Tensor:
        points = len(coords[0])
        channels = [p.shape[1] for p in planes]
        out = torch.empty(points, sum(channels))
        saved = []
        start = 0
        with _launch():
            for plane, xyz, border, width in zip(planes, coords, borders, channels):
                reads = torch.empty(points, 3, width)
                texels = torch.empty(points, 3, 2, dtype=torch.int32)
                weights = torch.empty(points, 3, 2)
                _triplane_forward(xyz.detach().numpy(), _channels_last(plane), plane.shape[-1], border,
                                  out[:, start:start + width].numpy(), reads.numpy(), texels.numpy(), weights.numpy())
                saved += [reads, texels, weights]
                start += width
        ctx.save_for_backward(*saved)
        ctx.plane_shapes = [p.shape for p in planes]
        return out

    @staticmethod
    def backward(ctx, grad_out: Tensor) -> Tuple[Optional[Tensor], ...]:
        saved = ctx.saved_tensors
        grad_out = grad_out.contiguous()
        grads = []
        start = 0
        with _launch():
            for k, (three, channels, height, width) in enumerate(ctx.plane_shapes):
                reads, texels, weights = saved[3 * k:3 * k + 3]
                grad_table = torch.zeros(three, height, width, channels)
                _triplane_backward(grad_out[:, start:start + channels].numpy(), reads.numpy(), texels.numpy(),
                                   weights.numpy(), width, grad_table.view(three, height * width, channels).numpy())
                grads.append(grad_table.permute(0, 3, 1, 2))
                start += channels
        return (None, None, *grads)


class _Trilinear(torch.autograd.Function):
    @staticmethod
    def forward(ctx, grid: Tensor, coords: Tensor) -> Tensor:
        points = len(coords)
        out = torch.empty(points)
        texels = torch.empty(points, 3, 2, dtype=torch.int32)
        weights = torch.empty(points, 3, 2)
        with _launch():
            _trilinear_forward(coords.detach().numpy(), grid.detach().contiguous()[0, 0].numpy(), out.numpy(),
                               texels.numpy(), weights.numpy())
        ctx.save_for_backward(texels, weights)
        ctx.grid_shape = grid.shape
        return out[:, None]

    @staticmethod
    def backward(ctx, grad_out: Tensor) -> Tuple[Tensor, None]:
        texels, weights = ctx.saved_tensors
        grad_grid = torch.zeros(ctx.grid_shape)
        with _launch():
            bounds = z_bounds(texels[:, 2, 0].numpy(), ctx.grid_shape[2], numba.get_num_threads())
            _trilinear_backward(grad_out.reshape(-1).contiguous().numpy(), texels.numpy(), weights.numpy(), bounds,
                                grad_grid[0, 0].numpy())
        return grad_grid, None


def applies(planes_or_grid: Tensor, coords: Tensor) -> bool:
    """Whether these kernels serve this lookup: float32 on the CPU, no gradient wanted for the positions."""
    return (coords.device.type == "cpu" and planes_or_grid.device.type == "cpu" and not coords.requires_grad
            and coords.dtype == planes_or_grid.dtype == torch.float32)


def triplane_products(lookups: Sequence[Lookup]) -> Tensor:
    """Triplane lookups of the same P points -> [P, sum C]: per lookup, the product of the three bilinear reads
    of its [3, C, R, R] planes (xy, xz, yz) at its [P, 3] coordinates in [-1, 1].

    Outside [-1, 1]: border=True reads the edge texels, False reads 0 (grid_sample's padding modes).
    Where no gradient is wanted (renders, lifting) the kernel keeps nothing for a backward."""
    planes = [p for p, _, _ in lookups]
    coords = tuple(c.contiguous() for _, c, _ in lookups)
    borders = tuple(b for _, _, b in lookups)
    if torch.is_grad_enabled() and any(p.requires_grad for p in planes):
        return _TriplaneProducts.apply(borders, coords, *planes)
    out = torch.empty(len(coords[0]), sum(p.shape[1] for p in planes))
    start = 0
    with _launch():
        for plane, xyz, border in zip(planes, coords, borders):
            width = plane.shape[1]
            _triplane_values(xyz.numpy(), _channels_last(plane), plane.shape[-1], border,
                             out[:, start:start + width].numpy())
            start += width
    return out


def trilinear(grid: Tensor, coords: Tensor) -> Tensor:
    """[1, 1, D, H, W] grid, [P, 3] coords (x, y, z) in [-1, 1] -> [P, 1] trilinear reads, 0 outside."""
    return _Trilinear.apply(grid, coords.contiguous())

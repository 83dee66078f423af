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

numba compiles the kernels on first use and caches them beside this module (a few seconds,
once per installation). Values match `grid_sample(align_corners=True)` to float rounding
(tests/test_plane_field.py). Gradients flow to the planes and the grid, not to the positions:
`PlaneField` uses these only where positions need none (no pose refinement).
"""

from __future__ import annotations

import threading
from contextlib import contextmanager
from typing import Iterator, Tuple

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
_FASTMATH = True
"""All of LLVM's fast-math flags, "nnan" and "ninf" included: the positions are finite. (The narrower set without
those two changed the rounding enough that a 300-step test field came out differently; it was not faster.)"""


@numba.njit(inline="always")
def _inside(index: int, resolution: int):
    """(index, 1) for a texel in [0, resolution), else (0, 0): texel 0 read with weight 0."""
    if 0 <= index < resolution:
        return index, np.float32(1.0)
    return 0, np.float32(0.0)


@numba.njit(inline="always")
def _bilinear_corners(u: float, v: float, resolution: int, border: bool):
    """Flat indices and weights of the four texels around (u, v) in [-1, 1] (align_corners=True).

    border: coordinates clamp to the edge texels; otherwise texels outside weigh 0."""
    last = np.float32(resolution - 1)
    x = (u + np.float32(1.0)) * np.float32(0.5) * last
    y = (v + np.float32(1.0)) * np.float32(0.5) * last
    if border:
        x = min(max(x, np.float32(0.0)), last)
        y = min(max(y, np.float32(0.0)), last)
    fx = np.floor(x)
    fy = np.floor(y)
    wx = x - fx
    wy = y - fy
    x0, in_x0 = _inside(int(fx), resolution)
    x1, in_x1 = _inside(int(fx) + 1, resolution)
    y0, in_y0 = _inside(int(fy), resolution)
    y1, in_y1 = _inside(int(fy) + 1, resolution)
    return (y0 * resolution + x0, y0 * resolution + x1, y1 * resolution + x0, y1 * resolution + x1,
            (np.float32(1.0) - wx) * (np.float32(1.0) - wy) * in_x0 * in_y0,
            wx * (np.float32(1.0) - wy) * in_x1 * in_y0,
            (np.float32(1.0) - wx) * wy * in_x0 * in_y1,
            wx * wy * in_x1 * in_y1)


@numba.njit(inline="always")
def _bilinear_read(table, plane: int, channel: int, i00: int, i01: int, i10: int, i11: int,
                   w00: float, w01: float, w10: float, w11: float):
    """Channel `channel` of plane `plane` of a [3, R*R, C] table, bilinear from four texels and their weights."""
    return (w00 * table[plane, i00, channel] + w01 * table[plane, i01, channel]
            + w10 * table[plane, i10, channel] + w11 * table[plane, i11, channel])


@numba.njit(parallel=True, fastmath=_FASTMATH, cache=True)
def _triplane_forward(coords, table, resolution, border, out, reads, corners, weights):  # pragma: no cover - numba
    """out[i] = xy * xz * yz plane reads of point i; reads, corners, weights kept for the backward.

    coords [P, 3]; table [3, R*R, C] channels last; out [P, C]; reads [P, 3, C]; corners,
    weights [P, 3, 4]. Plane p reads axes (0, 1), (0, 2), (1, 2): the first indexes columns.
    (`_triplane_values` without the stores is the faster kernel where no backward follows; with
    the stores added to it, it was twice as slow as this one.)"""
    channels = table.shape[2]
    for i in numba.prange(coords.shape[0]):
        for p in range(3):
            a = 0 if p < 2 else 1
            b = 1 if p == 0 else 2
            i00, i01, i10, i11, w00, w01, w10, w11 = _bilinear_corners(coords[i, a], coords[i, b], resolution, border)
            corners[i, p, 0] = i00
            corners[i, p, 1] = i01
            corners[i, p, 2] = i10
            corners[i, p, 3] = i11
            weights[i, p, 0] = w00
            weights[i, p, 1] = w01
            weights[i, p, 2] = w10
            weights[i, p, 3] = w11
            for c in range(channels):
                reads[i, p, c] = _bilinear_read(table, p, c, i00, i01, i10, i11, w00, w01, w10, w11)
        for c in range(channels):
            out[i, c] = reads[i, 0, c] * reads[i, 1, c] * reads[i, 2, c]


@numba.njit(parallel=True, fastmath=_FASTMATH, cache=True)
def _triplane_values(coords, table, resolution, border, out):  # pragma: no cover - numba
    """out[i] = xy * xz * yz plane reads of point i, nothing kept: renders and lifting, where no backward follows.

    The three planes' corners stay in registers and each channel's product is written once: 1.0-1.4x
    faster than `_triplane_forward` (ray-ordered points, 2 cores of an AMD EPYC: 524 288 points on
    64^2 planes of 4 channels 21.2 -> 14.8 ms, 65 536 on 128^2 of 8 channels 2.7 -> 2.1 ms)."""
    channels = table.shape[2]
    for i in numba.prange(coords.shape[0]):
        a00, a01, a10, a11, aw00, aw01, aw10, aw11 = _bilinear_corners(coords[i, 0], coords[i, 1], resolution, border)
        b00, b01, b10, b11, bw00, bw01, bw10, bw11 = _bilinear_corners(coords[i, 0], coords[i, 2], resolution, border)
        c00, c01, c10, c11, cw00, cw01, cw10, cw11 = _bilinear_corners(coords[i, 1], coords[i, 2], resolution, border)
        for c in range(channels):
            out[i, c] = (_bilinear_read(table, 0, c, a00, a01, a10, a11, aw00, aw01, aw10, aw11)
                         * _bilinear_read(table, 1, c, b00, b01, b10, b11, bw00, bw01, bw10, bw11)
                         * _bilinear_read(table, 2, c, c00, c01, c10, c11, cw00, cw01, cw10, cw11))


@numba.njit(parallel=True, fastmath=_FASTMATH, cache=True)
def _triplane_backward(grad_out, reads, corners, weights, grad_table):  # pragma: no cover - numba
    """grad_table [3, R*R, C] += the scatter of grad_out [P, C] through the product and the plane reads.

    One task per plane, so no two write the same texel. Finer tasks (channel halves, texel halves)
    balance two threads better but cost more than they gain: a loop over all C channels is the
    one numba vectorises (256^2 planes: 2.6 ms against 3.9-10.5 ms)."""
    channels = grad_out.shape[1]
    for p in numba.prange(3):
        q = 1 if p == 0 else 0
        r = 1 if p == 2 else 2
        for i in range(grad_out.shape[0]):
            for k in range(4):
                texel = corners[i, p, k]
                w = weights[i, p, k]
                for c in range(channels):
                    grad_table[p, texel, c] += w * grad_out[i, c] * reads[i, q, c] * reads[i, r, c]


@numba.njit(parallel=True, fastmath=_FASTMATH, cache=True)
def _trilinear_forward(coords, grid, out, corners, weights):  # pragma: no cover - numba
    """out[i] = trilinear read of grid [D, H, W] at coords[i] = (x->W, y->H, z->D) in [-1, 1]; 0 outside."""
    depth, height, width = grid.shape
    for i in numba.prange(coords.shape[0]):
        x = (coords[i, 0] + np.float32(1.0)) * np.float32(0.5) * np.float32(width - 1)
        y = (coords[i, 1] + np.float32(1.0)) * np.float32(0.5) * np.float32(height - 1)
        z = (coords[i, 2] + np.float32(1.0)) * np.float32(0.5) * np.float32(depth - 1)
        fx = np.floor(x)
        fy = np.floor(y)
        fz = np.floor(z)
        x0 = int(fx)
        y0 = int(fy)
        z0 = int(fz)
        total = np.float32(0.0)
        for k in range(8):
            dx = k & 1
            dy = (k >> 1) & 1
            dz = k >> 2
            xi = x0 + dx
            yi = y0 + dy
            zi = z0 + dz
            w = ((x - fx) if dx else (np.float32(1.0) - (x - fx))) \
                * ((y - fy) if dy else (np.float32(1.0) - (y - fy))) \
                * ((z - fz) if dz else (np.float32(1.0) - (z - fz)))
            if xi < 0 or xi >= width or yi < 0 or yi >= height or zi < 0 or zi >= depth:
                w = np.float32(0.0)
                xi = yi = zi = 0
            corners[i, k] = (zi * height + yi) * width + xi
            weights[i, k] = w
            total += w * grid[zi, yi, xi]
        out[i] = total


@numba.njit(fastmath=_FASTMATH, cache=True)
def _trilinear_backward(grad_out, corners, weights, grad_grid):  # pragma: no cover - numba
    """grad_grid (flat) += the scatter of grad_out [P] to each point's eight corners (one thread: few points)."""
    for i in range(grad_out.shape[0]):
        for k in range(8):
            grad_grid[corners[i, k]] += weights[i, k] * grad_out[i]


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


class _TriplaneProduct(torch.autograd.Function):
    @staticmethod
    def forward(ctx, planes: Tensor, coords: Tensor, border: bool) -> Tensor:
        channels, resolution = planes.shape[1], planes.shape[-1]
        points = len(coords)
        out = torch.empty(points, channels)
        reads = torch.empty(points, 3, channels)
        corners = torch.empty(points, 3, 4, dtype=torch.int32)
        weights = torch.empty(points, 3, 4)
        with _launch():
            _triplane_forward(coords.detach().numpy(), _channels_last(planes), resolution, border,
                              out.numpy(), reads.numpy(), corners.numpy(), weights.numpy())
        ctx.save_for_backward(reads, corners, weights)
        ctx.plane_shape = planes.shape
        return out

    @staticmethod
    def backward(ctx, grad_out: Tensor) -> Tuple[Tensor, None, None]:
        reads, corners, weights = ctx.saved_tensors
        three, channels, height, width = ctx.plane_shape
        grad_table = torch.zeros(three, height, width, channels)
        with _launch():
            _triplane_backward(grad_out.contiguous().numpy(), reads.numpy(), corners.numpy(), weights.numpy(),
                               grad_table.view(three, height * width, channels).numpy())
        return grad_table.permute(0, 3, 1, 2), None, None


class _Trilinear(torch.autograd.Function):
    @staticmethod
    def forward(ctx, grid: Tensor, coords: Tensor) -> Tensor:
        points = len(coords)
        out = torch.empty(points)
        corners = torch.empty(points, 8, dtype=torch.int32)
        weights = torch.empty(points, 8)
        with _launch():
            _trilinear_forward(coords.detach().numpy(), grid.detach().contiguous()[0, 0].numpy(), out.numpy(),
                               corners.numpy(), weights.numpy())
        ctx.save_for_backward(corners, weights)
        ctx.grid_shape = grid.shape
        return out[:, None]

    @staticmethod
    def backward(ctx, grad_out: Tensor) -> Tuple[Tensor, None]:
        corners, weights = ctx.saved_tensors
        grad_grid = torch.zeros(ctx.grid_shape)
        _trilinear_backward(grad_out.reshape(-1).contiguous().numpy(), corners.numpy(), weights.numpy(),
                            grad_grid.view(-1).numpy())
        return grad_grid, None


def applies(planes_or_grid: Tensor, coords: Tensor) -> bool:
    """Whether these kernels serve this lookup: float32 on the CPU, no gradient wanted for the positions."""
    return (coords.device.type == "cpu" and planes_or_grid.device.type == "cpu" and not coords.requires_grad
            and coords.dtype == planes_or_grid.dtype == torch.float32)


def triplane_product(planes: Tensor, coords: Tensor, border: bool) -> Tensor:
    """[3, C, R, R] planes (xy, xz, yz), [P, 3] coords in [-1, 1] -> [P, C] product of the three bilinear reads.

    Outside [-1, 1]: border=True reads the edge texels, False reads 0 (grid_sample's padding modes).
    Where no gradient is wanted (renders, lifting) the kernel keeps nothing for a backward."""
    coords = coords.contiguous()
    if torch.is_grad_enabled() and planes.requires_grad:
        return _TriplaneProduct.apply(planes, coords, border)
    out = torch.empty(len(coords), planes.shape[1])
    with _launch():
        _triplane_values(coords.numpy(), _channels_last(planes), planes.shape[-1], border, out.numpy())
    return out


def trilinear(grid: Tensor, coords: Tensor) -> Tensor:
    """[1, 1, D, H, W] grid, [P, 3] coords (x, y, z) in [-1, 1] -> [P, 1] trilinear reads, 0 outside."""
    return _Trilinear.apply(grid, coords.contiguous())

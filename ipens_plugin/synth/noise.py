"""Non-repeating procedural noise for the capture booth and the organs.

Structure from motion needs texture that never repeats (a checkerboard registers wrong
poses), so every surface colour comes from multi-octave value noise: random lattices at
doubling resolutions, smoothly upsampled and summed with amplitudes that fall slowly
with frequency (plenty of fine detail for features, large blobs for global structure).

- `fbm_2d(rng, size)`: one [size, size] field in [0, 1] (booth walls, floor, ceiling).
- `fbm_3d(rng, shape)`: one [X, Y, Z] field in [0, 1], looked up at 3D hit points of the
  plant and the pot, so the texture lives on the surface, not on the image.
- `sample_bilinear(image, uv)` and `sample_trilinear(volume, idx)`: vectorised lookups.
"""

from __future__ import annotations

from typing import Sequence, Tuple

import cv2
import numpy as np
from scipy import ndimage


def _normalise(field: np.ndarray) -> np.ndarray:
    lo, hi = np.percentile(field, [1.0, 99.0])
    return np.clip((field - lo) / max(hi - lo, 1e-9), 0.0, 1.0).astype(np.float32)


def fbm_2d(rng: np.random.Generator, size: int, base_cells: int = 3, falloff: float = 0.6,
           max_cells: int | None = None) -> np.ndarray:
    """[size, size] float32 in [0, 1]: value noise with octaves from `base_cells` up to `max_cells` (size/2)."""
    total = np.zeros((size, size), dtype=np.float32)
    cells, amplitude = base_cells, 1.0
    while cells <= min(size // 2, max_cells or size):
        lattice = rng.random((cells + 1, cells + 1)).astype(np.float32)
        total += amplitude * cv2.resize(lattice, (size, size), interpolation=cv2.INTER_CUBIC)
        cells *= 2
        amplitude *= falloff
    return _normalise(total)


def fbm_3d(
    rng: np.random.Generator, shape: Sequence[int], base_cells: int = 4, falloff: float = 0.65
) -> np.ndarray:
    """[X, Y, Z] float32 in [0, 1]: 3D value noise with octaves from `base_cells` up to ~shape/2 cells."""
    shape = tuple(int(s) for s in shape)
    total = np.zeros(shape, dtype=np.float32)
    cells, amplitude = base_cells, 1.0
    while cells <= min(shape) // 2:
        lattice = rng.random((cells + 1,) * 3).astype(np.float32)
        zoom = [s / (cells + 1) for s in shape]
        up = ndimage.zoom(lattice, zoom, order=1, mode="nearest", grid_mode=True)
        total += amplitude * up[: shape[0], : shape[1], : shape[2]]
        cells *= 2
        amplitude *= falloff
    return _normalise(total)


def sample_bilinear(image: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinear lookup of float32 `image` [H, W, C] at `uv` [N, 2] in [0, 1] (u along W, v along H)."""
    h, w = image.shape[:2]
    n = len(uv)
    cols = 1024
    rows = -(-n // cols)
    maps = np.zeros((2, rows * cols), dtype=np.float32)  # cv2.remap wants < 32767 rows
    maps[0, :n] = np.clip(uv[:, 0], 0.0, 1.0) * (w - 1)
    maps[1, :n] = np.clip(uv[:, 1], 0.0, 1.0) * (h - 1)
    out = cv2.remap(image, maps[0].reshape(rows, cols), maps[1].reshape(rows, cols),
                    interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return out.reshape(rows * cols, -1)[:n]


def sample_trilinear(volume: np.ndarray, points: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Trilinear lookup of `volume` [X, Y, Z] at world `points` [N, 3] mapped from box [lo, hi]."""
    scale = (np.asarray(volume.shape) - 1) / (np.asarray(hi) - np.asarray(lo))
    idx = (points - np.asarray(lo)) * scale
    return ndimage.map_coordinates(volume, idx.T, order=1, mode="nearest").astype(np.float32)


def box_bounds(points: np.ndarray, margin: float) -> Tuple[np.ndarray, np.ndarray]:
    """Axis-aligned bounds of `points` [N, 3] grown by `margin` on every side."""
    return points.min(axis=0) - margin, points.max(axis=0) + margin

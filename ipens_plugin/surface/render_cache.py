"""On-disk cache of what a trained field renders for each dataset frame: each frame is rendered once per field.

The weight-free segmenter (inside `ns-train`) and the export (`ns-export`, a later process)
both need every frame's colour, depth and opacity. Rendering a 320x240 frame costs about as
much as 40 training steps on a CPU, so both read one render, cached here:
`<root>/<field key>/<frame key>.npz`. The field key digests the field's weights, the frame
key the camera (pose in the training frame, intrinsics, size), the stride and the box whose
in-box depth was rendered (`surface/box_depth.py`); any change renders anew. A render at
stride 1 also answers requests at a coarser stride (every stride-th pixel of it).

Beside each render, the frame's surface points refined against the photos (`surface/refine.py`)
are kept by pixel (`<frame key>.refined.npz`, keyed also by the depth refined and the
refinement's settings): refinement is per point, so a later request refines only the pixels
no earlier one did. The segmenter's and the export's renders differ (stride, in-box depth), so
this serves a second export of the same field (the demo's true-mask run, a re-export with
other settings) and a second round of clicks on it.

Entries are written to a temporary file and renamed into place, so a crash leaves no
half-written file. Only the renders of the `keep_fields` most recently used fields are
kept; older fields' folders are removed when a new field is first cached.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Tuple

import numpy as np

RENDER_CACHE_VERSION = 1


@dataclass(frozen=True)
class FrameRender:
    """One frame's render at `stride` (1 = every pixel): arrays [H, W] or [H, W, 3], training-frame depths."""

    rgb: np.ndarray
    """uint8 rendered colour."""
    depth: np.ndarray
    """float32 median depth along each ray (training units)."""
    accumulation: np.ndarray
    """float32 opacity along each ray."""
    box_depth: np.ndarray
    """float32 median depth of the samples inside `box` (training units; inf where none)."""
    box_accumulation: np.ndarray
    """float32 opacity of the samples inside `box`."""
    box: np.ndarray
    """[2, 3] training-frame box of `box_depth`."""
    stride: int
    """The stride the frame was rendered at (its rays are those of the camera at that stride)."""
    step: int = 1
    """Every step-th of those rays is kept here (see `every`)."""

    def every(self, stride: int) -> "FrameRender":
        """This render at a stride that is a multiple of its own: every (stride / self.stride)-th ray."""
        if stride % self.stride:
            raise ValueError(f"render cache: a stride-{self.stride} render cannot give stride {stride}")
        step = stride // self.stride
        pick = (slice(None, None, step), slice(None, None, step))
        return FrameRender(self.rgb[pick], self.depth[pick], self.accumulation[pick], self.box_depth[pick],
                           self.box_accumulation[pick], self.box, self.stride, step)


def frame_key(camera_numbers: np.ndarray, stride: int, box: np.ndarray) -> str:
    """Key of one frame's render: its camera (pose, intrinsics, size as numbers), stride and box."""
    parts = [RENDER_CACHE_VERSION, stride, *np.round(np.asarray(camera_numbers, np.float64).ravel(), 6),
             *np.round(np.asarray(box, np.float64).ravel(), 6)]
    return hashlib.sha256(repr(parts).encode()).hexdigest()[:24]


def refined_key(frame: str, in_box: bool, refinement: object) -> str:
    """Key of one frame's refined points: its render's `frame_key`, whether its in-box depth (True) or the whole
    ray's was refined, and the refinement's settings (a dataclass whose repr holds them all)."""
    return hashlib.sha256(repr((RENDER_CACHE_VERSION, frame, in_box, refinement)).encode()).hexdigest()[:24]


class RenderCache:
    """Frame renders of trained fields under `root` (None: nothing is cached)."""

    def __init__(self, root: Optional[Path], keep_fields: int = 3) -> None:
        self.root = None if root is None else Path(root)
        self.keep_fields = keep_fields
        self.hits = 0
        self.misses = 0

    def load(self, field_key: str, key: str) -> Optional[FrameRender]:
        """The cached render, or None (also for an entry that cannot be read: it is rendered again)."""
        if self.root is None:
            return None
        path = self.root / field_key / f"{key}.npz"
        try:
            with np.load(path) as data:
                render = FrameRender(
                    data["rgb"], data["depth"], data["accumulation"], data["box_depth"], data["box_accumulation"],
                    data["box"], int(data["stride"]),
                )
        except (OSError, KeyError, ValueError):
            self.misses += 1
            return None
        os.utime(path.parent)
        self.hits += 1
        return render

    def save(self, field_key: str, key: str, render: FrameRender) -> None:
        """Store `render`; a new field's folder first makes room by removing the least recently used ones."""
        self._write(field_key, f"{key}.npz", rgb=render.rgb, depth=render.depth, accumulation=render.accumulation,
                    box_depth=render.box_depth, box_accumulation=render.box_accumulation, box=render.box,
                    stride=render.stride)

    def load_refined(self, field_key: Optional[str], key: Optional[str]) -> Tuple[np.ndarray, np.ndarray]:
        """(pixels [M] int64, ascending flat indices into the frame's render; points [M, 3] float64 refined) cached
        for this frame, empty when none (or unreadable: those pixels are refined again)."""
        empty = (np.zeros(0, np.int64), np.zeros((0, 3)))
        if self.root is None or field_key is None or key is None:
            return empty
        try:
            with np.load(self.root / field_key / f"{key}.refined.npz") as data:
                pixels, points = data["pixels"].astype(np.int64), data["points"].astype(np.float64)
        except (OSError, KeyError, ValueError):
            return empty
        if pixels.shape != (len(points),) or points.shape[1:] != (3,):
            return empty
        return pixels, points

    def save_refined(self, field_key: str, key: str, pixels: np.ndarray, points: np.ndarray) -> None:
        """Store a frame's refined points by pixel (every pixel refined so far: the entry is replaced)."""
        order = np.argsort(pixels, kind="stable")
        self._write(field_key, f"{key}.refined.npz", pixels=np.asarray(pixels, np.int64)[order],
                    points=np.asarray(points, np.float64)[order])

    def _write(self, field_key: str, name: str, **arrays: np.ndarray) -> None:
        if self.root is None:
            return
        folder = self.root / field_key
        if not folder.is_dir():
            self._prune()
            folder.mkdir(parents=True, exist_ok=True)
        handle, temporary = tempfile.mkstemp(dir=folder, suffix=".npz.tmp")
        with os.fdopen(handle, "wb") as stream:
            np.savez(stream, **arrays)
        os.replace(temporary, folder / name)

    def _prune(self) -> None:
        """Remove all but the `keep_fields - 1` most recently used field folders."""
        if not self.root.is_dir():
            return
        folders = sorted((p for p in self.root.iterdir() if p.is_dir()), key=lambda p: p.stat().st_mtime, reverse=True)
        for old in folders[max(self.keep_fields - 1, 0):]:
            shutil.rmtree(old, ignore_errors=True)

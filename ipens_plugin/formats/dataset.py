"""Reading a nerfstudio dataset (docs/formats.md §1) without nerfstudio: frames, cameras, units.

Everything here is in the dataset frame of transforms.json (camera-to-world, OpenGL
convention: x right, y up, camera looks down -z) and in pixels of the original images.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import List, Optional, Tuple

import numpy as np

from ipens_plugin.geometry.units import DEFAULT_UNITS


class DatasetError(ValueError):
    """A dataset folder that is not a readable nerfstudio dataset."""


@dataclass(frozen=True)
class DatasetFrames:
    """The frames of transforms.json with their pinhole cameras."""

    root: Path
    file_paths: List[str]
    """`file_path` of each frame as written in transforms.json."""
    c2w: np.ndarray
    """[F, 4, 4] camera-to-world in the dataset frame, OpenGL convention."""
    intrinsics: np.ndarray
    """[F, 4] fx, fy, cx, cy in pixels."""
    sizes_wh: List[Tuple[int, int]]
    """(width, height) in pixels of each frame."""
    units: str

    def image_path(self, index: int) -> Path:
        return self.root / self.file_paths[index]

    def __len__(self) -> int:
        return len(self.file_paths)


def _frame_value(frame: dict, meta: dict, key: str) -> Optional[float]:
    value = frame.get(key, meta.get(key))
    return None if value is None else float(value)


def load_dataset_frames(root: Path) -> DatasetFrames:
    """Read transforms.json of `root` (a folder) into DatasetFrames."""
    root = Path(root)
    meta_path = root / "transforms.json"
    if not meta_path.is_file():
        raise DatasetError(f"dataset: {meta_path} not found (expected a nerfstudio dataset folder)")
    meta = json.loads(meta_path.read_text())
    frames = meta.get("frames") or []
    if not frames:
        raise DatasetError(f"dataset: {meta_path} has no frames")
    paths, c2w, intr, sizes = [], [], [], []
    for k, frame in enumerate(frames):
        values = {key: _frame_value(frame, meta, key) for key in ("fl_x", "fl_y", "cx", "cy", "w", "h")}
        missing = [key for key, v in values.items() if v is None]
        if missing:
            raise DatasetError(f"dataset: frame {k} of {meta_path} lacks {', '.join(missing)}")
        paths.append(str(frame["file_path"]))
        c2w.append(np.asarray(frame["transform_matrix"], dtype=np.float64))
        intr.append([values["fl_x"], values["fl_y"], values["cx"], values["cy"]])
        sizes.append((int(values["w"]), int(values["h"])))
    return DatasetFrames(
        root=root,
        file_paths=paths,
        c2w=np.stack(c2w),
        intrinsics=np.asarray(intr, dtype=np.float64),
        sizes_wh=sizes,
        units=str(meta.get("units", DEFAULT_UNITS)),
    )

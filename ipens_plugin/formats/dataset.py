"""Reading a nerfstudio dataset (docs/formats.md §1) without nerfstudio: frames, cameras, units.

Everything here is in the dataset frame of transforms.json (camera-to-world, OpenGL
convention: x right, y up, camera looks down -z) and in pixels of the original images.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Dict, List, Optional, Tuple

import numpy as np

from ipens_plugin.geometry.units import DEFAULT_UNITS


class DatasetError(ValueError):
    """A dataset folder that is not a readable nerfstudio dataset."""

    def __init__(self, message: str, field: str = "", reason: str = "") -> None:
        super().__init__(message)
        self.field = field
        """JSON path of the faulty field of transforms.json, e.g. "frames[3].fl_x"; '' for the whole file."""
        self.reason = reason or message
        """What is wrong, without the file's and field's names (`ipens-check` names them itself)."""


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


def read_transforms(root: Path) -> Dict[str, Any]:
    """The decoded transforms.json of dataset folder `root`, or a DatasetError naming the file."""
    meta_path = Path(root) / "transforms.json"
    if not meta_path.is_file():
        raise DatasetError(f"dataset: {meta_path} not found (expected a nerfstudio dataset folder)",
                           reason="not found (expected a nerfstudio dataset folder)")
    try:
        meta = json.loads(meta_path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise DatasetError(f"dataset: cannot read {meta_path} as JSON: {err}", reason=f"not valid JSON: {err}") from err
    if not isinstance(meta, dict):
        raise DatasetError(f"dataset: {meta_path} must hold a JSON object", reason="must hold a JSON object")
    return meta


def check_dataset_frames(root: Path, meta: Dict[str, Any]) -> Tuple[Optional[DatasetFrames], List[DatasetError]]:
    """Every malformed frame of a decoded transforms.json (not just the first), and its DatasetFrames when none is.

    Only the file's own structure is checked here; whether the images exist and the poses
    are rotations is `ipens_plugin.checks`' business.
    """
    root = Path(root)
    meta_path = root / "transforms.json"
    frames = meta.get("frames") or []
    if not isinstance(frames, list) or not frames:
        return None, [DatasetError(f"dataset: {meta_path} has no frames", field="frames", reason="no frames")]
    errors: List[DatasetError] = []
    paths, c2w, intr, sizes = [], [], [], []
    for k, frame in enumerate(frames):
        try:
            path, pose, values = _parse_frame(k, frame, meta, meta_path)
        except DatasetError as err:
            errors.append(err)
            continue
        paths.append(path)
        c2w.append(pose)
        intr.append([values["fl_x"], values["fl_y"], values["cx"], values["cy"]])
        sizes.append((int(values["w"]), int(values["h"])))
    if errors:
        return None, errors
    return DatasetFrames(
        root=root,
        file_paths=paths,
        c2w=np.stack(c2w),
        intrinsics=np.asarray(intr, dtype=np.float64),
        sizes_wh=sizes,
        units=str(meta.get("units", DEFAULT_UNITS)),
    ), []


def _parse_frame(k: int, frame: Any, meta: dict, meta_path: Path) -> Tuple[str, np.ndarray, Dict[str, float]]:
    def fail(field: str, reason: str) -> DatasetError:
        return DatasetError(f"dataset: frame {k} of {meta_path}: {reason}", field=f"frames[{k}]{field}", reason=reason)

    if not isinstance(frame, dict):
        raise fail("", "each frame must be an object")
    try:
        values = {key: _frame_value(frame, meta, key) for key in ("fl_x", "fl_y", "cx", "cy", "w", "h")}
    except (TypeError, ValueError) as err:
        raise fail("", f"intrinsics must be numbers ({err})") from err
    missing = [key for key, v in values.items() if v is None]
    if missing:
        raise DatasetError(f"dataset: frame {k} of {meta_path} lacks {', '.join(missing)}",
                           field=f"frames[{k}].{missing[0]}", reason=f"lacks {', '.join(missing)}")
    if not isinstance(frame.get("file_path"), str) or not frame["file_path"]:
        raise fail(".file_path", "lacks file_path (the image, relative to the dataset folder)")
    try:
        pose = np.asarray(frame.get("transform_matrix"), dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise fail(".transform_matrix", f"expected a 4x4 matrix of numbers ({err})") from err
    if pose.shape == (3, 4):
        pose = np.vstack([pose, [0.0, 0.0, 0.0, 1.0]])
    if pose.shape != (4, 4) or not np.isfinite(pose).all():
        raise fail(".transform_matrix", f"expected a 4x4 matrix of finite numbers, got shape {pose.shape}")
    return str(frame["file_path"]), pose, values  # type: ignore[return-value]


def load_dataset_frames(root: Path) -> DatasetFrames:
    """Read transforms.json of `root` (a folder) into DatasetFrames (the first fault is raised)."""
    frames, errors = check_dataset_frames(Path(root), read_transforms(root))
    if errors:
        raise errors[0]
    assert frames is not None
    return frames

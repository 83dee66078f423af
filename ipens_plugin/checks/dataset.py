"""The dataset folder (docs/formats.md §1): transforms.json, its frames, cameras and images."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Dict, List, Optional

from ipens_plugin.checks.cameras import intrinsics_problems, orbit_problems, pose_problems
from ipens_plugin.checks.images import check_images
from ipens_plugin.checks.problems import Problem, error, located, warning
from ipens_plugin.formats.dataset import DatasetError, DatasetFrames, check_dataset_frames, read_transforms
from ipens_plugin.formats.prompts import normalise_frame_path


@dataclass(frozen=True)
class DatasetCheck:
    """The problems of a dataset, and what later checks need of it."""

    frames: Optional[DatasetFrames]
    """None when transforms.json could not be read into frames."""
    images_ok: bool
    """Whether every image decoded (the rear-frame finder reads them again)."""
    problems: List[Problem]


def check_dataset(
    data: Path, workers: Optional[int] = None, progress: Optional[Callable[[int], None]] = None
) -> DatasetCheck:
    """Every problem of dataset folder `data`; `progress` is called with 1 after each image is decoded."""
    data = Path(data)
    if not data.is_dir():
        return DatasetCheck(None, False, [error(str(data), "not a folder (expected a nerfstudio dataset folder)")])
    meta_path = data / "transforms.json"
    try:
        meta = read_transforms(data)
    except DatasetError as err:
        return DatasetCheck(None, False, [error(located(meta_path, err.field), err.reason)])
    frames, errors = check_dataset_frames(data, meta)
    problems = [error(located(meta_path, err.field), err.reason) for err in errors]
    if "units" not in meta:
        problems.append(warning(located(meta_path, "units"),
                                'no "units": traits will be in dataset units ("unit"); add e.g. "units": "cm"'))
    if frames is None:
        return DatasetCheck(None, False, problems)
    problems += _repeated_file_paths(frames)
    image_problems, images_ok = check_images(frames, workers=workers, progress=progress)
    problems += image_problems + intrinsics_problems(frames) + pose_problems(frames) + orbit_problems(frames)
    return DatasetCheck(frames, images_ok, problems)


def _repeated_file_paths(frames: DatasetFrames) -> List[Problem]:
    """One image named by two frames: prompts naming it by `image` could mean either."""
    first: Dict[str, int] = {}
    problems = []
    for index, path in enumerate(frames.file_paths):
        key = normalise_frame_path(path)
        if key in first:
            problems.append(error(located(frames.root / "transforms.json", f"frames[{index}].file_path"),
                                  f"{path!r} is also frame {first[key]}'s image"))
        else:
            first[key] = index
    return problems

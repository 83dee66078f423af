"""The prompts file (docs/formats.md §2) against its dataset: format, clicks the cameras see, rear frames.

The format is validated by `formats/prompts.py` (what `ns-train` refuses), here with every
fault at once; the rear-frame report is the one `prompting/rear_frames.py` gives, early.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable, List, Optional

from ipens_plugin.checks.cameras import click_problems
from ipens_plugin.checks.problems import Problem, error, located, warning
from ipens_plugin.formats.dataset import DatasetFrames
from ipens_plugin.formats.prompts import PromptError, PromptSet, check_prompts, read_prompts_document
from ipens_plugin.prompting.rear_frames import find_rear_frames, rear_frames_without_prompts


@dataclass(frozen=True)
class PromptsCheck:
    prompts: Optional[PromptSet]
    """None unless the file is valid against the dataset."""
    problems: List[Problem]


def check_prompts_file(path: Path, frames: Optional[DatasetFrames]) -> PromptsCheck:
    """Every format fault of the prompts file at `path`, and the clicks whose rays miss the plant's box."""
    try:
        document = read_prompts_document(path)
    except PromptError as err:
        return PromptsCheck(None, [error(str(path), err.reason)])
    if frames is None:
        return PromptsCheck(None, [warning(str(path), "not checked: its dataset's transforms.json must be fixed first")])
    prompts, errors = check_prompts(document, frames.file_paths, frames.sizes_wh)
    problems = [error(located(path, err.field), err.reason) for err in errors]
    if prompts is not None:
        problems += click_problems(frames, prompts, str(path))
    return PromptsCheck(prompts, problems)


def rear_frame_problems(
    frames: DatasetFrames,
    prompts: PromptSet,
    prompts_path: Path,
    workers: Optional[int] = None,
    progress: Optional[Callable[[int], None]] = None,
) -> List[Problem]:
    """A warning when rear frames (seen from behind frame 0) have targets without prompts: occluded organs
    then go uncorrected. The message is the training callback's report."""
    paths = [frames.image_path(i) for i in range(len(frames))]
    rear = find_rear_frames(paths, reference=0, sizes_wh=frames.sizes_wh, workers=workers, progress=progress)
    status = rear_frames_without_prompts(rear, prompts)
    if not rear.frames or not status.targets_without_rear_prompt:
        return []
    return [warning(located(prompts_path, "targets"), status.message(frames.file_paths))]

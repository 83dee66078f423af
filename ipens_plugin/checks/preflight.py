"""All checks of one plant's inputs in order: dataset, prompts, masks, rear frames (`ipens-check`, `ns-train`).

Each check runs on what the earlier ones could read, and every problem found is kept, so
one run lists everything to fix. Nothing is written anywhere.
"""

from __future__ import annotations

from pathlib import Path
from typing import Callable, List, Optional

from ipens_plugin.checks.cameras import capture_order_problems
from ipens_plugin.checks.dataset import check_dataset
from ipens_plugin.checks.masks import check_masks_dir
from ipens_plugin.checks.problems import Problem
from ipens_plugin.checks.prompts import check_prompts_file, rear_frame_problems


def check_inputs(
    data: Path,
    prompts: Optional[Path] = None,
    masks_dir: Optional[Path] = None,
    rear_frames: bool = True,
    capture_order: bool = False,
    workers: Optional[int] = None,
    progress: Optional[Callable[[int], None]] = None,
) -> List[Problem]:
    """Every problem of dataset `data` and, when given, its prompts file and masks folder.

    `rear_frames`: also warn when rear frames have targets without prompts (reads the images
    once more, down-scaled). `capture_order`: the frames must be in a capture order whose camera path
    is continuous (what SAM2, which treats frame order as time, needs). `progress` is called with 1 per image read.
    """
    dataset = check_dataset(data, workers=workers, progress=progress)
    problems = list(dataset.problems)
    prompt_set = None
    if prompts is not None:
        checked = check_prompts_file(prompts, dataset.frames)
        problems += checked.problems
        prompt_set = checked.prompts
    if dataset.frames is None:
        return problems
    if capture_order:
        problems += capture_order_problems(dataset.frames)
    if masks_dir is not None:
        problems += check_masks_dir(masks_dir, dataset.frames, prompt_set)
    if rear_frames and prompts is not None and prompt_set is not None and dataset.images_ok:
        problems += rear_frame_problems(dataset.frames, prompt_set, Path(prompts), workers, progress)
    return problems

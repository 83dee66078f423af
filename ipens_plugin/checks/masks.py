"""The label-PNG folder of `--pipeline.segmenter masks` (docs/formats.md §3), as the `masks` segmenter reads it."""

from __future__ import annotations

from pathlib import Path
from typing import Dict, List, Optional

from ipens_plugin.checks.problems import Problem, error, warning
from ipens_plugin.formats.dataset import DatasetError, DatasetFrames
from ipens_plugin.formats.label_images import MasksError
from ipens_plugin.formats.prompts import PromptSet
from ipens_plugin.segmenters.frames import frame_stems
from ipens_plugin.segmenters.masks import ids_not_among, no_mask_error, read_frame_mask, unknown_ids_summary


def check_masks_dir(masks_dir: Path, frames: DatasetFrames, prompts: Optional[PromptSet]) -> List[Problem]:
    """Every mask file's faults (unreadable, not single-channel uint8/uint16, not its image's size) and ids
    that are not targets (training sets those to 0, hence a warning; unchecked without `prompts`)."""
    masks_dir = Path(masks_dir)
    if not masks_dir.is_dir():
        return [error(str(masks_dir), "the masks folder does not exist")]
    try:
        stems = frame_stems(frames.file_paths)
    except DatasetError as err:
        return [error(str(frames.root / "transforms.json"), str(err))]
    targets = sorted(prompts.ids) if prompts is not None else None
    problems: List[Problem] = []
    unknown: Dict[int, List[str]] = {}
    found = 0
    for index, stem in enumerate(stems):
        path = masks_dir / f"{stem}.png"
        if not path.is_file():
            continue
        found += 1
        try:
            labels = read_frame_mask(path, frames.sizes_wh[index], frames.file_paths[index])
        except MasksError as err:
            problems.append(error(f"{path} (frames[{index}])", str(err).removeprefix("masks: ")))
            continue
        for v in ids_not_among(labels, targets) if targets is not None else []:
            unknown.setdefault(v, []).append(path.name)
    if not found:
        problems.append(error(str(masks_dir), str(no_mask_error(masks_dir, stems)).removeprefix("masks: ")))
    if unknown:
        problems.append(warning(str(masks_dir), f"ids not among the prompt targets {targets}, which training sets "
                                                f"to 0: {unknown_ids_summary(unknown)}"))
    return problems

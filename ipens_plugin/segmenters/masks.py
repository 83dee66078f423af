"""Precomputed label images as a segmenter (docs/formats.md §3).

`DIR/<image file stem>.png`: single-channel uint8 or uint16 PNG, same size as the
image, pixel value = target id, 0 = none of the targets. A frame without a file is left
out of the result (no information, not "all background").

Ids in a file that are not targets of the prompts file are an error by default: such
a folder most likely belongs to another prompts file or numbering, and silently
training on it would give wrong instances. `unknown_ids="drop"` instead sets them to 0
with one warning per run (useful with ground-truth folders that label more organs
than were prompted).
"""

from __future__ import annotations

import warnings
from pathlib import Path
from typing import Collection, Dict, List, Literal, Sequence, Tuple, Union

import numpy as np

from ipens_plugin.formats.label_images import MasksError, read_label_png
from ipens_plugin.formats.prompts import PromptSet
from ipens_plugin.segmenters.base import FrameLabels, FrameSource, Segmenter
from ipens_plugin.segmenters.frames import frame_size_wh, frame_stems


class UnknownMaskIdsWarning(UserWarning):
    """Ids in the masks that no prompt target has were set to 0 (`unknown_ids="drop"`)."""


def read_frame_mask(path: Path, size_wh: Tuple[int, int], image_name: str) -> np.ndarray:
    """One frame's label image [H, W], refused unless it has its image's size (`ipens-check` shares this)."""
    labels = read_label_png(path)
    width, height = size_wh
    if labels.shape != (height, width):
        raise MasksError(
            f"masks: {path} is {labels.shape[1]}x{labels.shape[0]} px but its image "
            f"{image_name} is {width}x{height}; masks must be in original resolution"
        )
    return labels


def ids_not_among(labels: np.ndarray, targets: Collection[int]) -> List[int]:
    """Sorted ids of a label image that are not among `targets` (0 = none is never one)."""
    return sorted({int(v) for v in np.unique(labels) if v != 0} - set(targets))


UNKNOWN_IDS_DETAILED = 5
"""Ids listed with their files; the rest by id alone (masks of a whole scene's organs can hold dozens)."""


def unknown_ids_summary(unknown: Dict[int, List[str]]) -> str:
    """"5 (in 12 files, e.g. frame_00000.png), ... and 3 more: 9, 11, 12": ids not among the targets, the first
    UNKNOWN_IDS_DETAILED with the mask files holding them."""
    ids = sorted(unknown)
    text = ", ".join(f"{v} (in {len(unknown[v])} file{'s' if len(unknown[v]) > 1 else ''}, e.g. {unknown[v][0]})"
                     for v in ids[:UNKNOWN_IDS_DETAILED])
    rest = ids[UNKNOWN_IDS_DETAILED:]
    return text + (f" and {len(rest)} more: {', '.join(map(str, rest))}" if rest else "")


def no_mask_error(masks_dir: Path, stems: Sequence[str]) -> MasksError:
    """A folder with no mask for any frame: most likely named differently from the images."""
    example = f"{stems[0]}.png" if stems else "<image stem>.png"
    return MasksError(
        f"masks: {masks_dir} holds no mask for any of the {len(stems)} frames "
        f"(expected files named after the images, e.g. {example})"
    )


class PrecomputedMasksSegmenter(Segmenter):
    """Reads per-frame label images from a folder instead of segmenting."""

    name = "masks"

    def __init__(self, masks_dir: Union[Path, str], unknown_ids: Literal["error", "drop"] = "error") -> None:
        if unknown_ids not in ("error", "drop"):
            raise ValueError(f"masks: unknown_ids must be 'error' or 'drop', got {unknown_ids!r}")
        self.masks_dir = Path(masks_dir)
        self.unknown_ids = unknown_ids

    def cache_key(self) -> str:
        # The files' contents matter; the mask cache fingerprints the dataset, not this
        # folder, so name the folder and every file's size and mtime here.
        entries = []
        if self.masks_dir.is_dir():
            for path in sorted(self.masks_dir.glob("*.png")):
                stat = path.stat()
                entries.append(f"{path.name}:{stat.st_size}:{stat.st_mtime_ns}")
        return f"masks({self.masks_dir.resolve()};unknown_ids={self.unknown_ids};{','.join(entries)})"

    def segment(self, frames: FrameSource, prompts: PromptSet) -> FrameLabels:
        if not self.masks_dir.is_dir():
            raise MasksError(f"masks: folder {self.masks_dir} does not exist")
        stems = frame_stems([frames.file_path(i) for i in range(len(frames))])
        targets = set(prompts.ids)
        result: FrameLabels = {}
        unknown: Dict[int, List[str]] = {}
        for index, stem in enumerate(stems):
            path = self.masks_dir / f"{stem}.png"
            if not path.is_file():
                continue
            labels = read_frame_mask(path, frame_size_wh(frames, index), frames.file_path(index))
            extra = ids_not_among(labels, targets)
            if extra:
                if self.unknown_ids == "error":
                    raise MasksError(
                        f"masks: {path} holds ids {extra} that are not targets of the prompts "
                        f"(targets: {sorted(targets)}); fix the folder or the prompts, or drop them "
                        "with unknown_ids='drop'"
                    )
                for v in extra:
                    unknown.setdefault(v, []).append(path.name)
                labels = np.where(np.isin(labels, extra), 0, labels).astype(np.uint16)
            result[index] = labels
        if not result:
            raise no_mask_error(self.masks_dir, stems)
        if unknown:
            warnings.warn(f"masks: ids not among the prompt targets were set to 0: {unknown_ids_summary(unknown)}",
                          UnknownMaskIdsWarning, stacklevel=2)
        return result

"""Label images (docs/formats.md §3): one single-channel PNG per frame, pixel value = target id.

`DIR/<image file stem>.png`, uint8 or uint16, the image's size, 0 = none of the targets.
The `masks` segmenter reads them; the mask cache writes and reads them.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np


class MasksError(ValueError):
    """A masks folder that does not follow docs/formats.md §3; the message names the file."""


def read_label_png(path: Path) -> np.ndarray:
    """One docs/formats.md §3 label image as [H, W] uint16 (checks channels and dtype, not size)."""
    data = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if data is None:
        raise MasksError(f"masks: cannot read {path} as an image")
    if data.ndim != 2:
        raise MasksError(
            f"masks: {path} has {data.shape[2]} channels; expected a single-channel (grayscale) "
            "uint8 or uint16 PNG whose pixel value is the target id"
        )
    if data.dtype not in (np.uint8, np.uint16):
        raise MasksError(f"masks: {path} has dtype {data.dtype}; expected uint8 or uint16")
    return data.astype(np.uint16, copy=False)


def write_label_png(path: Path, labels: np.ndarray) -> None:
    """Write [H, W] target ids as a uint16 PNG (lossless, so any id up to 65535 survives)."""
    if not cv2.imwrite(str(path), labels.astype(np.uint16)):
        raise OSError(f"cannot write {path}")

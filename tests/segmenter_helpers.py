"""A tiny real dataset on disk for the segmenter, masks and cache tests."""

from __future__ import annotations

import json
from pathlib import Path
from typing import List

import cv2
import numpy as np


def moving_discs(n_frames: int, width: int, height: int) -> List[np.ndarray]:
    """RGB frames of two coloured discs sliding over a grey background."""
    frames = []
    for k in range(n_frames):
        image = np.full((height, width, 3), 90, dtype=np.uint8)
        shift = int(round(k * width / (4 * max(n_frames - 1, 1))))
        cv2.circle(image, (width // 4 + shift, height // 2), max(height // 6, 3), (220, 40, 40), -1)
        cv2.circle(image, (3 * width // 4 - shift, height // 3), max(height // 8, 3), (40, 200, 60), -1)
        frames.append(image)
    return frames


def write_dataset(root: Path, images: List[np.ndarray]) -> Path:
    """A nerfstudio dataset (docs/formats.md §1) holding `images` as PNGs."""
    (root / "images").mkdir(parents=True, exist_ok=True)
    height, width = images[0].shape[:2]
    frames = []
    for k, image in enumerate(images):
        file_path = f"images/frame_{k:05d}.png"
        cv2.imwrite(str(root / file_path), cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
        c2w = np.eye(4)
        c2w[0, 3] = 0.1 * k
        frames.append({"file_path": file_path, "transform_matrix": c2w.tolist()})
    meta = {"fl_x": 50.0, "fl_y": 50.0, "cx": width / 2, "cy": height / 2, "w": width, "h": height, "frames": frames}
    (root / "transforms.json").write_text(json.dumps(meta))
    return root


def _box_around(x: int, y: int, width: int, height: int) -> List[int]:
    rx, ry = max(width // 8, 2), max(height // 6, 2)
    return [max(x - rx, 0), max(y - ry, 0), min(x + rx, width), min(y + ry, height)]


def prompts_doc(width: int, height: int, frame: int) -> dict:
    """Prompts (docs/formats.md §2) for the two discs of `moving_discs`, both on `frame`."""
    return {
        "version": 1,
        "targets": [
            {"id": 3, "label": "grain", "prompts": [{"frame": frame, "points": [[width // 4, height // 2]], "point_labels": [1]}]},
            {"id": 7, "label": "leaf", "prompts": [{"frame": frame, "box": _box_around(3 * width // 4, height // 3, width, height)}]},
        ],
    }

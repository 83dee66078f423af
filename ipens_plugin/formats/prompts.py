"""The prompts file (docs/formats.md §2): dataclasses, loading, validation and writing.

Validation happens here, against the dataset's frame list and image sizes, so that a
bad click fails in milliseconds at start-up instead of after minutes of training.
All coordinates are pixels (x right, y down) in the original image resolution.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple

import numpy as np

from ipens_plugin.formats.atomic import atomic_write_text

PROMPTS_VERSION = 1
KNOWN_LABELS = ("grain", "panicle", "leaf", "stem")


class PromptError(ValueError):
    """A prompts file that does not follow docs/formats.md §2; the message names target and field."""


@dataclass(frozen=True)
class FramePrompt:
    """Clicks and/or a box for one target on one key frame."""

    frame_index: int
    """0-based index into the `frames` list of transforms.json."""
    points_px: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), dtype=np.float32))
    """[K, 2] click positions in pixels (x right, y down), original resolution."""
    point_labels: np.ndarray = field(default_factory=lambda: np.zeros((0,), dtype=np.int64))
    """[K] 1 for a positive click, 0 for a negative one."""
    box_px: Optional[Tuple[float, float, float, float]] = None
    """[x0, y0, x1, y1] in pixels, or None."""


@dataclass(frozen=True)
class TargetPrompts:
    """One target (an organ instance) and all its prompts."""

    id: int
    label: str
    prompts: Tuple[FramePrompt, ...]


@dataclass(frozen=True)
class PromptSet:
    """All targets of one plant; several targets may share key frames (one interaction, many targets)."""

    targets: Tuple[TargetPrompts, ...]

    @property
    def ids(self) -> List[int]:
        return [t.id for t in self.targets]

    @property
    def labels(self) -> Dict[int, str]:
        return {t.id: t.label for t in self.targets}

    def key_frames(self) -> List[int]:
        """Sorted frame indices that carry at least one prompt."""
        return sorted({p.frame_index for t in self.targets for p in t.prompts})

    def on_frame(self, frame_index: int) -> List[Tuple[TargetPrompts, FramePrompt]]:
        """Every (target, prompt) pair given on `frame_index`."""
        return [(t, p) for t in self.targets for p in t.prompts if p.frame_index == frame_index]


def _normalise_path(path: str) -> str:
    """'./images/a.png' and 'images/a.png' name the same frame."""
    posix = Path(path).as_posix()
    return posix[2:] if posix.startswith("./") else posix


def _fail(target: Any, field_name: str, message: str) -> PromptError:
    return PromptError(f"prompts: target {target}: field '{field_name}': {message}")


def parse_prompts(
    data: Dict[str, Any], frame_paths: Sequence[str], image_sizes_wh: Sequence[Tuple[int, int]]
) -> PromptSet:
    """Validate a decoded prompts document against the dataset and build a PromptSet.

    Args:
        data: the decoded JSON document.
        frame_paths: `file_path` of every frame of transforms.json, in order.
        image_sizes_wh: (width, height) in pixels of every frame, in order.
    """
    if not isinstance(data, dict):
        raise PromptError("prompts: the file must hold a JSON object with 'version' and 'targets'")
    if data.get("version") != PROMPTS_VERSION:
        raise PromptError(
            f"prompts: field 'version': expected {PROMPTS_VERSION}, got {data.get('version')!r}"
        )
    raw_targets = data.get("targets")
    if not isinstance(raw_targets, list) or not raw_targets:
        raise PromptError("prompts: field 'targets': expected a non-empty list")
    by_path = {_normalise_path(p): i for i, p in enumerate(frame_paths)}
    seen: Dict[int, int] = {}
    targets: List[TargetPrompts] = []
    for position, raw in enumerate(raw_targets):
        name = f"#{position}"
        if not isinstance(raw, dict):
            raise _fail(name, "targets", "each target must be an object")
        tid = raw.get("id")
        if not isinstance(tid, int) or isinstance(tid, bool) or tid <= 0:
            raise _fail(name, "id", f"expected a positive integer, got {tid!r}")
        name = f"{tid}"
        if tid in seen:
            raise _fail(name, "id", f"duplicate id (also target #{seen[tid]})")
        seen[tid] = position
        label = raw.get("label")
        if not isinstance(label, str) or not label.strip():
            raise _fail(name, "label", "expected a non-empty string")
        raw_prompts = raw.get("prompts")
        if not isinstance(raw_prompts, list) or not raw_prompts:
            raise _fail(name, "prompts", "expected a non-empty list")
        prompts = tuple(
            _parse_frame_prompt(name, k, rp, by_path, len(frame_paths), image_sizes_wh)
            for k, rp in enumerate(raw_prompts)
        )
        targets.append(TargetPrompts(id=tid, label=label.strip(), prompts=prompts))
    return PromptSet(targets=tuple(targets))


def _parse_frame_prompt(
    target: str,
    k: int,
    raw: Any,
    by_path: Dict[str, int],
    n_frames: int,
    image_sizes_wh: Sequence[Tuple[int, int]],
) -> FramePrompt:
    where = f"prompts[{k}]"
    if not isinstance(raw, dict):
        raise _fail(target, where, "each prompt must be an object")
    if ("image" in raw) == ("frame" in raw):
        raise _fail(target, f"{where}.image/frame", "name the frame by exactly one of 'image' or 'frame'")
    if "image" in raw:
        key = _normalise_path(str(raw["image"]))
        if key not in by_path:
            raise _fail(target, f"{where}.image", f"{raw['image']!r} is not a file_path of transforms.json")
        index = by_path[key]
    else:
        index = raw["frame"]
        if not isinstance(index, int) or isinstance(index, bool) or not 0 <= index < n_frames:
            raise _fail(target, f"{where}.frame", f"expected an index in [0, {n_frames - 1}], got {index!r}")
    width, height = image_sizes_wh[index]
    points = np.zeros((0, 2), dtype=np.float32)
    labels = np.zeros((0,), dtype=np.int64)
    if "points" in raw or "point_labels" in raw:
        if "points" not in raw or "point_labels" not in raw:
            raise _fail(target, f"{where}.point_labels", "'points' and 'point_labels' must come together")
        try:
            points = np.asarray(raw["points"], dtype=np.float32).reshape(-1, 2)
            labels = np.asarray(raw["point_labels"], dtype=np.int64).reshape(-1)
        except (TypeError, ValueError) as err:
            raise _fail(target, f"{where}.points", f"expected [[x, y], ...] pixel pairs ({err})") from err
        if len(points) != len(labels):
            raise _fail(target, f"{where}.point_labels", f"{len(labels)} labels for {len(points)} points")
        if not np.isin(labels, (0, 1)).all():
            raise _fail(target, f"{where}.point_labels", "labels must be 1 (positive) or 0 (negative)")
        outside = ~((points[:, 0] >= 0) & (points[:, 0] < width) & (points[:, 1] >= 0) & (points[:, 1] < height))
        if outside.any():
            bad = points[np.argmax(outside)].tolist()
            raise _fail(target, f"{where}.points", f"point {bad} lies outside the {width}x{height} image")
    box = None
    if "box" in raw:
        try:
            x0, y0, x1, y1 = (float(v) for v in raw["box"])
        except (TypeError, ValueError) as err:
            raise _fail(target, f"{where}.box", "expected [x0, y0, x1, y1]") from err
        if not (0 <= x0 < x1 <= width and 0 <= y0 < y1 <= height):
            raise _fail(target, f"{where}.box", f"{raw['box']} is not inside the {width}x{height} image")
        box = (x0, y0, x1, y1)
    if box is None and len(points) == 0:
        raise _fail(target, where, "a prompt needs 'points' with 'point_labels' and/or a 'box'")
    if box is None and not (labels == 1).any():
        raise _fail(target, f"{where}.point_labels", "a prompt without a box needs at least one positive point")
    return FramePrompt(frame_index=index, points_px=points, point_labels=labels, box_px=box)


def load_prompts(
    path: Path, frame_paths: Sequence[str], image_sizes_wh: Sequence[Tuple[int, int]]
) -> PromptSet:
    """Read and validate a prompts file (docs/formats.md §2)."""
    path = Path(path)
    if not path.is_file():
        raise PromptError(f"prompts: file {path} does not exist")
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise PromptError(f"prompts: {path} is not valid JSON: {err}") from err
    return parse_prompts(data, frame_paths, image_sizes_wh)


def prompts_to_dict(prompts: PromptSet) -> Dict[str, Any]:
    """The JSON document of docs/formats.md §2 for `prompts` (frames named by index)."""
    targets = []
    for target in prompts.targets:
        entries = []
        for p in target.prompts:
            entry: Dict[str, Any] = {"frame": int(p.frame_index)}
            if len(p.points_px):
                entry["points"] = [[round(float(x), 2), round(float(y), 2)] for x, y in p.points_px]
                entry["point_labels"] = [int(v) for v in p.point_labels]
            if p.box_px is not None:
                entry["box"] = [round(float(v), 2) for v in p.box_px]
            entries.append(entry)
        targets.append({"id": int(target.id), "label": target.label, "prompts": entries})
    return {"version": PROMPTS_VERSION, "targets": targets}


def save_prompts(path: Path, prompts: PromptSet) -> None:
    """Write `prompts` atomically as docs/formats.md §2 JSON."""
    atomic_write_text(Path(path), json.dumps(prompts_to_dict(prompts), indent=2) + "\n")

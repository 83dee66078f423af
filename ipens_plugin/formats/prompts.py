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

    def __init__(self, message: str, field: str = "", reason: str = "") -> None:
        super().__init__(message)
        self.field = field
        """JSON path of the faulty field, e.g. "targets[3].prompts[0].point_labels"; '' for the whole file."""
        self.reason = reason or message
        """What is wrong, without the field's name (`ipens-check` names the field itself)."""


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


def normalise_frame_path(path: str) -> str:
    """'./images/a.png' and 'images/a.png' name the same frame."""
    posix = Path(path).as_posix()
    return posix[2:] if posix.startswith("./") else posix


def _fail(target: Any, position: int, field_name: str, message: str) -> PromptError:
    path = f"targets[{position}]" + ("" if field_name == "targets" else f".{field_name}")
    return PromptError(f"prompts: target {target}: field '{field_name}': {message}", field=path,
                       reason=f"target {target}: {message}")


def _top_level(field_name: str, message: str) -> PromptError:
    return PromptError(f"prompts: field '{field_name}': {message}", field=field_name, reason=message)


def parse_prompts(
    data: Dict[str, Any], frame_paths: Sequence[str], image_sizes_wh: Sequence[Tuple[int, int]]
) -> PromptSet:
    """Validate a decoded prompts document against the dataset and build a PromptSet.

    Raises the first fault `check_prompts` finds (in document order).

    Args:
        data: the decoded JSON document.
        frame_paths: `file_path` of every frame of transforms.json, in order.
        image_sizes_wh: (width, height) in pixels of every frame, in order.
    """
    prompts, errors = check_prompts(data, frame_paths, image_sizes_wh)
    if errors:
        raise errors[0]
    assert prompts is not None
    return prompts


def check_prompts(
    data: Any, frame_paths: Sequence[str], image_sizes_wh: Sequence[Tuple[int, int]]
) -> Tuple[Optional[PromptSet], List[PromptError]]:
    """Every fault of a decoded prompts document, not just the first, and its PromptSet when there is none.

    A user fixing a file by hand should see all of it at once: each target, and each prompt
    of a target, is checked on its own (one fault each, the first of its fields).
    """
    if not isinstance(data, dict):
        return None, [PromptError("prompts: the file must hold a JSON object with 'version' and 'targets'")]
    errors: List[PromptError] = []
    if data.get("version") != PROMPTS_VERSION:
        errors.append(_top_level("version", f"expected {PROMPTS_VERSION}, got {data.get('version')!r}"))
    raw_targets = data.get("targets")
    if not isinstance(raw_targets, list) or not raw_targets:
        return None, [*errors, _top_level("targets", "expected a non-empty list")]
    by_path = {normalise_frame_path(p): i for i, p in enumerate(frame_paths)}
    seen: Dict[int, int] = {}
    targets: List[TargetPrompts] = []
    for position, raw in enumerate(raw_targets):
        try:
            targets.append(_parse_target(position, raw, seen, by_path, frame_paths, image_sizes_wh, errors))
        except PromptError as err:
            errors.append(err)
    return (None if errors else PromptSet(targets=tuple(targets))), errors


def _parse_target(
    position: int,
    raw: Any,
    seen: Dict[int, int],
    by_path: Dict[str, int],
    frame_paths: Sequence[str],
    image_sizes_wh: Sequence[Tuple[int, int]],
    errors: List[PromptError],
) -> TargetPrompts:
    """One target; a fault of the target itself is raised, those of its prompts go to `errors`."""
    name = f"#{position}"
    if not isinstance(raw, dict):
        raise _fail(name, position, "targets", "each target must be an object")
    tid = raw.get("id")
    if not isinstance(tid, int) or isinstance(tid, bool) or tid <= 0:
        raise _fail(name, position, "id", f"expected a positive integer, got {tid!r}")
    name = f"{tid}"
    if tid in seen:
        raise _fail(name, position, "id", f"duplicate id (also target #{seen[tid]})")
    seen[tid] = position
    label = raw.get("label")
    if not isinstance(label, str) or not label.strip():
        raise _fail(name, position, "label", "expected a non-empty string")
    raw_prompts = raw.get("prompts")
    if not isinstance(raw_prompts, list) or not raw_prompts:
        raise _fail(name, position, "prompts", "expected a non-empty list")
    prompts = []
    for k, rp in enumerate(raw_prompts):
        try:
            prompts.append(_parse_frame_prompt(name, position, k, rp, by_path, len(frame_paths), image_sizes_wh))
        except PromptError as err:
            errors.append(err)
    return TargetPrompts(id=tid, label=label.strip(), prompts=tuple(prompts))


def _parse_frame_prompt(
    target: str,
    position: int,
    k: int,
    raw: Any,
    by_path: Dict[str, int],
    n_frames: int,
    image_sizes_wh: Sequence[Tuple[int, int]],
) -> FramePrompt:
    where = f"prompts[{k}]"
    if not isinstance(raw, dict):
        raise _fail(target, position, where, "each prompt must be an object")
    if ("image" in raw) == ("frame" in raw):
        raise _fail(target, position, f"{where}.image/frame", "name the frame by exactly one of 'image' or 'frame'")
    if "image" in raw:
        key = normalise_frame_path(str(raw["image"]))
        if key not in by_path:
            raise _fail(target, position, f"{where}.image", f"{raw['image']!r} is not a file_path of transforms.json")
        index = by_path[key]
    else:
        index = raw["frame"]
        if not isinstance(index, int) or isinstance(index, bool) or not 0 <= index < n_frames:
            raise _fail(target, position, f"{where}.frame", f"expected an index in [0, {n_frames - 1}], got {index!r}")
    width, height = image_sizes_wh[index]
    points = np.zeros((0, 2), dtype=np.float32)
    labels = np.zeros((0,), dtype=np.int64)
    if "points" in raw or "point_labels" in raw:
        if "points" not in raw or "point_labels" not in raw:
            raise _fail(target, position, f"{where}.point_labels", "'points' and 'point_labels' must come together")
        try:
            points = np.asarray(raw["points"], dtype=np.float32).reshape(-1, 2)
            labels = np.asarray(raw["point_labels"], dtype=np.int64).reshape(-1)
        except (TypeError, ValueError) as err:
            raise _fail(target, position, f"{where}.points", f"expected [[x, y], ...] pixel pairs ({err})") from err
        if len(points) != len(labels):
            raise _fail(target, position, f"{where}.point_labels", f"{len(labels)} labels for {len(points)} points")
        if not np.isin(labels, (0, 1)).all():
            raise _fail(target, position, f"{where}.point_labels", "labels must be 1 (positive) or 0 (negative)")
        outside = ~((points[:, 0] >= 0) & (points[:, 0] < width) & (points[:, 1] >= 0) & (points[:, 1] < height))
        if outside.any():
            bad = points[np.argmax(outside)].tolist()
            raise _fail(target, position, f"{where}.points", f"point {bad} lies outside the {width}x{height} image")
    box = None
    if "box" in raw:
        try:
            x0, y0, x1, y1 = (float(v) for v in raw["box"])
        except (TypeError, ValueError) as err:
            raise _fail(target, position, f"{where}.box", "expected [x0, y0, x1, y1]") from err
        if not (0 <= x0 < x1 <= width and 0 <= y0 < y1 <= height):
            raise _fail(target, position, f"{where}.box", f"{raw['box']} is not inside the {width}x{height} image")
        box = (x0, y0, x1, y1)
    if box is None and len(points) == 0:
        raise _fail(target, position, where, "a prompt needs 'points' with 'point_labels' and/or a 'box'")
    if box is None and not (labels == 1).any():
        raise _fail(target, position, f"{where}.point_labels", "a prompt without a box needs at least one positive point")
    return FramePrompt(frame_index=index, points_px=points, point_labels=labels, box_px=box)


def read_prompts_document(path: Path) -> Any:
    """The decoded JSON of a prompts file, or a PromptError naming the file (missing, unreadable, not JSON)."""
    path = Path(path)
    if not path.is_file():
        raise PromptError(f"prompts: file {path} does not exist", reason="the file does not exist")
    try:
        return json.loads(path.read_text())
    except (OSError, UnicodeDecodeError) as err:
        raise PromptError(f"prompts: cannot read {path}: {err}", reason=f"cannot read the file: {err}") from err
    except json.JSONDecodeError as err:
        raise PromptError(f"prompts: {path} is not valid JSON: {err}", reason=f"not valid JSON: {err}") from err


def load_prompts(
    path: Path, frame_paths: Sequence[str], image_sizes_wh: Sequence[Tuple[int, int]]
) -> PromptSet:
    """Read and validate a prompts file (docs/formats.md §2)."""
    return parse_prompts(read_prompts_document(path), frame_paths, image_sizes_wh)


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

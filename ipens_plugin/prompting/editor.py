"""The prompts being edited in the viewer: targets and their clicks, turned into a PromptSet on demand.

The viewer panel is thin glue around this: every button edits a `PromptEditor`, and
"Segment" / "Save prompts" ask it for a validated PromptSet (docs/formats.md §2), so a click the
file format would reject is refused with the same message as a bad prompts file.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

from ipens_plugin.formats.prompts import FramePrompt, PromptSet, TargetPrompts, parse_prompts, prompts_to_dict


@dataclass
class Click:
    """One positive or negative click of one target on one key frame."""

    target_id: int
    frame_index: int
    pixel: Tuple[float, float]
    """(x, y) in pixels of the key frame, original resolution."""
    positive: bool
    point_training: Optional[np.ndarray] = None
    """[3] surface point in nerfstudio's training frame, for the marker; None until known."""


@dataclass
class EditedTarget:
    id: int
    label: str
    boxes: Dict[int, Tuple[float, float, float, float]] = field(default_factory=dict)
    """Boxes by frame index, kept from a loaded prompts file (the viewer does not draw boxes)."""


class PromptEditor:
    """Targets, the active one, and every click, in the order they were given."""

    def __init__(self) -> None:
        self.targets: List[EditedTarget] = []
        self.clicks: List[Click] = []
        self.active_id: Optional[int] = None

    @classmethod
    def from_prompt_set(cls, prompts: Optional[PromptSet]) -> "PromptEditor":
        """An editor holding the targets, clicks and boxes of `prompts` (e.g. the run's prompts file)."""
        editor = cls()
        if prompts is None:
            return editor
        for target in prompts.targets:
            edited = EditedTarget(id=target.id, label=target.label)
            for prompt in target.prompts:
                if prompt.box_px is not None:
                    edited.boxes[prompt.frame_index] = prompt.box_px
                for (x, y), label in zip(prompt.points_px.tolist(), prompt.point_labels.tolist()):
                    editor.clicks.append(Click(target.id, prompt.frame_index, (float(x), float(y)), bool(label)))
            editor.targets.append(edited)
        editor.active_id = editor.targets[0].id if editor.targets else None
        return editor

    def target(self, target_id: int) -> EditedTarget:
        for target in self.targets:
            if target.id == target_id:
                return target
        raise KeyError(f"no target {target_id}")

    def add_target(self, label: str) -> int:
        """A new target with the next free id; it becomes the active one."""
        label = label.strip()
        if not label:
            raise ValueError("a target needs a label")
        new_id = max((t.id for t in self.targets), default=0) + 1
        self.targets.append(EditedTarget(id=new_id, label=label))
        self.active_id = new_id
        return new_id

    def remove_target(self, target_id: int) -> None:
        self.targets = [t for t in self.targets if t.id != target_id]
        self.clicks = [c for c in self.clicks if c.target_id != target_id]
        if self.active_id == target_id:
            self.active_id = self.targets[0].id if self.targets else None

    def set_active(self, target_id: int) -> None:
        self.target(target_id)
        self.active_id = target_id

    def add_click(
        self, frame_index: int, pixel: Tuple[float, float], positive: bool, point_training: Optional[np.ndarray] = None
    ) -> Click:
        """A click of the active target on `frame_index`."""
        if self.active_id is None:
            raise ValueError("add a target before clicking")
        click = Click(self.active_id, int(frame_index), (float(pixel[0]), float(pixel[1])), bool(positive), point_training)
        self.clicks.append(click)
        return click

    def clicks_of(self, target_id: Optional[int]) -> List[Tuple[int, Click]]:
        """(index into `clicks`, click) of one target."""
        return [(k, c) for k, c in enumerate(self.clicks) if c.target_id == target_id]

    def remove_click(self, index: int) -> Click:
        if not 0 <= index < len(self.clicks):
            raise IndexError(f"no click #{index}")
        return self.clicks.pop(index)

    def prompt_set(self) -> PromptSet:
        """Every target with at least one click or box, its clicks grouped by frame (not yet validated)."""
        targets = []
        for target in self.targets:
            frames: List[int] = []
            for click in self.clicks:
                if click.target_id == target.id and click.frame_index not in frames:
                    frames.append(click.frame_index)
            frames += [f for f in target.boxes if f not in frames]
            prompts = []
            for frame in frames:
                here = [c for c in self.clicks if c.target_id == target.id and c.frame_index == frame]
                prompts.append(
                    FramePrompt(
                        frame_index=frame,
                        points_px=np.asarray([c.pixel for c in here], dtype=np.float32).reshape(-1, 2),
                        point_labels=np.asarray([int(c.positive) for c in here], dtype=np.int64),
                        box_px=target.boxes.get(frame),
                    )
                )
            if prompts:
                targets.append(TargetPrompts(id=target.id, label=target.label, prompts=tuple(prompts)))
        return PromptSet(targets=tuple(targets))

    def validated(self, frame_paths: Sequence[str], image_sizes_wh: Sequence[Tuple[int, int]]) -> PromptSet:
        """The PromptSet, checked exactly as a prompts file is (raises PromptError naming target and field)."""
        return parse_prompts(prompts_to_dict(self.prompt_set()), frame_paths, image_sizes_wh)

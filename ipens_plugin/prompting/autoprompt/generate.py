"""From detections on key frames to a prompts file's PromptSet (docs/formats.md §2).

Every detection becomes its own target (ids 1, 2, ... in the order the frames come, then by score)
labelled with its class name. Detections on different frames are not linked: which leaf on
frame 30 is which leaf on frame 0 is not something a 2D detector knows, so the same organ
seen on two key frames gives two targets; merge them by giving one target both prompts.
"""

from __future__ import annotations

from typing import Callable, Iterable, List, Optional, Sequence, Tuple

from ipens_plugin.prompting.autoprompt.pnp_points import GridMode, pnp_points
from ipens_plugin.prompting.autoprompt.yolo_onnx import Detection
from ipens_plugin.formats.prompts import FramePrompt, PromptSet, TargetPrompts


def frame_prompt(frame_index: int, det: Detection, grid_size: int, radius: int, grid_mode: GridMode) -> Optional[FramePrompt]:
    """The positive-negative-positive points and the box of one detection, or None if its mask is empty."""
    points = pnp_points(det.mask, det.box_px, grid_size=grid_size, radius=radius, grid_mode=grid_mode)
    if points is None:
        return None
    return FramePrompt(
        frame_index=frame_index, points_px=points.points_px, point_labels=points.labels, box_px=points.box_px
    )


def prompts_from_detections(
    detections: Iterable[Tuple[int, Sequence[Detection]]],
    class_name: Callable[[int], str],
    grid_size: int = 3,
    radius: int = 1,
    grid_mode: GridMode = "scaled",
) -> PromptSet:
    """One target per detection with a non-empty mask.

    `detections` yields (frame index, that frame's detections) pairs, e.g. a dict's
    `.items()` or a generator running the model frame by frame: each frame's full-size
    masks are turned into points and can be freed before the next frame is read.
    """
    targets: List[TargetPrompts] = []
    for frame_index, frame_dets in detections:
        for det in sorted(frame_dets, key=lambda d: -d.score):
            prompt = frame_prompt(frame_index, det, grid_size, radius, grid_mode)
            if prompt is None:
                continue
            targets.append(TargetPrompts(id=len(targets) + 1, label=class_name(det.class_id), prompts=(prompt,)))
    return PromptSet(targets=tuple(targets))

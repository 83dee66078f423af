"""Which SAM2 runs carry which target to which frame: per-target key frames, open or closed orbits (pure).

SAM2 tracks every object on its own (sam2 1.1.0, `SAM2VideoPredictor.propagate_in_video`
runs `_run_single_frame_inference` per object, on that object's own memory). An object
that has no prompt on the frame a pass starts from is carried there from memory alone, and
in a reverse pass its prompts behind it give it no object pointers
(`only_obj_ptrs_in_the_past_for_eval` in the sam2.1 configs;
`SAM2Base._prepare_memory_conditioned_features`). So each target
must be carried from its *own* key frames: targets are grouped by their set of key frames,
and each group gets its own video (one SAM2 inference state) and its own passes, in which
every frame is reached from the group's nearest key frame.

A group's video is the frames in capture order (`capture_order.py`). On a closed orbit it
is rotated to start just after the midpoint of the gap that wraps from the last key frame
round to the first: the passes then never cross the video's ends, and the frames after the
last key frame are carried on from the first one, as on the turntable they are.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Dict, List, Sequence, Tuple

PLAN_VERSION = 2
"""Changes whenever the same prompts would give other passes (part of the mask cache key). 1: one plan
for the union of all key frames, open sequence, transforms.json order."""


@dataclass(frozen=True)
class Pass:
    """One `propagate_in_video` call: from video frame `start`, `count` further frames, forward or in reverse."""

    start: int
    count: int
    reverse: bool


@dataclass(frozen=True)
class GroupPlan:
    """The targets that share one set of key frames, the video they are tracked in, and its passes."""

    target_ids: Tuple[int, ...]
    """In prompts-file order."""
    video_frames: Tuple[int, ...]
    """Dataset frame index at each video index (the frames in capture order, rotated on a closed orbit)."""
    passes: Tuple[Pass, ...]


def propagation_passes(key_frames: Sequence[int], n_frames: int) -> List[Pass]:
    """Passes over a video of `n_frames` so every frame comes from its nearest key frame.

    Between key frames a and b, frames a..(a+b)//2 go forward from a and the rest in
    reverse from b (a frame midway takes the earlier key); before the first key frame in
    reverse, after the last forward, to the ends of the video.
    """
    keys = sorted(set(int(k) for k in key_frames))
    if not keys:
        raise ValueError("sam2: no key frames")
    if keys[0] < 0 or keys[-1] >= n_frames:
        raise ValueError(f"sam2: key frames {keys} outside a video of {n_frames} frames")
    passes: List[Pass] = []
    for i, key in enumerate(keys):
        low = 0 if i == 0 else (keys[i - 1] + key) // 2 + 1
        high = n_frames - 1 if i == len(keys) - 1 else (key + keys[i + 1]) // 2
        if key > low:
            passes.append(Pass(key, key - low, True))
        passes.append(Pass(key, high - key, False))
    return passes


def group_plan(
    target_ids: Sequence[int], key_frames: Sequence[int], capture: Sequence[int], circular: bool
) -> GroupPlan:
    """The plan of targets sharing `key_frames` (dataset indices) over frames in capture order `capture`."""
    n = len(capture)
    position = {frame: p for p, frame in enumerate(capture)}
    keys = sorted(position[k] for k in set(key_frames))
    start = 0
    if circular:
        # the wrap gap runs from the last key to the first one round the loop; split it at its
        # midpoint as propagation_passes splits any other gap, and start the video right after
        start = ((keys[-1] + keys[0] + n) // 2 + 1) % n
    video = tuple(capture[(start + j) % n] for j in range(n))
    passes = propagation_passes([(k - start) % n for k in keys], n)
    return GroupPlan(tuple(int(t) for t in target_ids), video, tuple(passes))


def plan_groups(
    target_key_frames: Dict[int, Sequence[int]], capture: Sequence[int], circular: bool
) -> List[GroupPlan]:
    """One plan per set of key frames.

    Args:
        target_key_frames: target id -> its key frames (dataset indices), in prompts-file order.
        capture: dataset frame indices in capture order (every frame once).
        circular: the orbit is closed (frame capture[-1] is next to capture[0]).
    """
    if sorted(capture) != list(range(len(capture))):
        raise ValueError("sam2: the capture order must hold every frame once")
    groups: Dict[Tuple[int, ...], List[int]] = {}
    for target_id, keys in target_key_frames.items():
        groups.setdefault(tuple(sorted(set(int(k) for k in keys))), []).append(int(target_id))
    return [group_plan(ids, keys, capture, circular) for keys, ids in groups.items()]

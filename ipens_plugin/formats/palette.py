"""Instance colours: one fixed, distinct colour per target id, the same in PLY files, JSON and the viewer."""

from __future__ import annotations

import colorsys
from typing import List, Sequence, Tuple

NO_TARGET_RGB = (128, 128, 128)
_GOLDEN = 0.618033988749895


def instance_colour(target_id: int) -> Tuple[int, int, int]:
    """RGB (0-255) of `target_id`; hues step by the golden ratio so neighbours in id differ strongly."""
    if target_id <= 0:
        return NO_TARGET_RGB
    hue = (0.11 + target_id * _GOLDEN) % 1.0
    value = 0.95 if target_id % 2 else 0.75
    r, g, b = colorsys.hsv_to_rgb(hue, 0.85, value)
    return int(round(r * 255)), int(round(g * 255)), int(round(b * 255))


def instance_colours(target_ids: Sequence[int]) -> List[Tuple[int, int, int]]:
    """`instance_color` of each id."""
    return [instance_colour(int(t)) for t in target_ids]

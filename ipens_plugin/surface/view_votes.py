"""Each exported point's target from the 2D masks of the frames that see it.

The mask grid scores each target on cells of about 0.5 cm (128^3 over a plant's box of
~67 cm), and a ray's votes spread over the 8 corners of every cell its samples cross. A rice
grain is smaller than that (0.37 x 0.53 x 0.34 cm on the generated `rice-high` plant, 0.2 cm
from the next grain), and stems are 2 px wide in the images, so labels read from the grid at
an exported point bleed across neighbouring grains and from grains onto the stems they sit on.
At the point itself the same vote needs no cells: project the point into every masked frame,
keep the frames whose rendered surface does not lie in front of it (it is visible there), and
count what their masks say at its pixel. The score is the grid's formula,
V_i = (1 + lambda_i) n_i / n_seen - lambda_i, with n_seen the frames that see the point and
n_i those whose mask says target i there. Only targets the grid gives a score above its floor
(some ray of theirs reached the point's cell) may claim the point, so the grid still decides
where in 3D a target can be and the views decide at the pixel.

Measured on rice-high (ground-truth masks, ipens-lite 3000 steps, export without refinement;
benchmarks/bench_lifting.py) the figures are in docs/how-it-works.md, "Export".
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Dict, Sequence, Tuple

import numpy as np

from ipens_plugin.geometry.cameras import project_points

VISIBLE_WITHIN_CM = 0.5
"""A frame sees a point when the point lies no further than this behind the frame's rendered surface at its pixel."""


@dataclass
class ViewMasks:
    """The 2D masks the grid was lifted from, for labelling exported points by the views that see them."""

    frame_channels: Dict[int, np.ndarray]
    """Dataset frame index -> [H, W] channel map (1..N: the grid's targets in order, 0 none; `datamanager.channel_map`);
    frames without one give no information."""
    lambdas: np.ndarray
    """[N] lambda of each of the grid's targets, in the grid's order (`LiftingConfig.lambdas`)."""


def view_vote_scores(
    points: np.ndarray,
    c2w: np.ndarray,
    intrinsics: np.ndarray,
    frame_channels: Dict[int, np.ndarray],
    occluder_z_depth: Sequence[np.ndarray],
    stride: int,
    lambdas: np.ndarray,
    visible_within: float,
) -> Tuple[np.ndarray, np.ndarray]:
    """([P, N] score of each target at each point from the masks of the frames that see it, [P] how many see it).

    points: [P, 3] dataset frame. c2w [F, 4, 4] and intrinsics [F, 4] of every dataset frame;
    frame_channels: frame index -> [H, W] channel map (1..N, 0 none; frames without one give no
    information); occluder_z_depth: per frame, [H / stride, W / stride] rendered z-depth where
    opaque, inf elsewhere (`FrameSurface.occluder_z_depth`); lambdas [N] per target; visible_within
    in dataset units. Points no frame sees get -lambda_i for every target.
    """
    n_targets = len(lambdas)
    votes = np.zeros((len(points), n_targets), np.float32)
    seen = np.zeros(len(points), np.float32)
    for frame_index, channels in frame_channels.items():
        pixels, z = project_points(points, c2w[frame_index], intrinsics[frame_index])
        height, width = channels.shape
        with np.errstate(invalid="ignore"):
            x, y = np.floor(pixels[:, 0]), np.floor(pixels[:, 1])
            in_frame = (z > 0) & (x >= 0) & (y >= 0) & (x < width) & (y < height)
        x = np.where(in_frame, x, 0).astype(np.int64)
        y = np.where(in_frame, y, 0).astype(np.int64)
        occluder = occluder_z_depth[frame_index]
        in_front = occluder[np.minimum(y // stride, occluder.shape[0] - 1), np.minimum(x // stride, occluder.shape[1] - 1)]
        visible = in_frame & (z <= in_front + visible_within)
        seen += visible
        channel = channels[y, x].astype(np.int64)
        hit = visible & (channel > 0)
        np.add.at(votes, (np.nonzero(hit)[0], channel[hit] - 1), 1.0)
    fraction = votes / np.maximum(seen, 1.0)[:, None]
    lambdas = np.asarray(lambdas, np.float32)[None]
    return (1 + lambdas) * fraction - lambdas, seen

"""Target-guided ray sampling: rays on the prompted organs' pixels while the field trains.

A rice grain is 1-2 px in 300x400 frames and about 100 of the 6 million rays a 3000-step
`ipens-lite` training draws land on it, so the field never puts density there and the
grain cannot be lifted whatever its masks say (issue 21: the field's density at every true
grain point of a tall rice plant was 0). When the 2D masks exist before training (the
`masks` and `sam2` segmenters need no field), a share of every batch is drawn from each
target's masked pixels, every target alike, so a grain gets as many rays as a leaf. The
masks are dilated by a few pixels: an organ's outline needs the background beside it as
much as its inside.
"""

from __future__ import annotations

from typing import List, Optional

import torch
import torch.nn.functional as F
from torch import Tensor


class TargetPixels:
    """Per target, the (dilated) pixels its masks mark in the training images, to draw rays from."""

    def __init__(self, channel_maps: Tensor, dilation_px: int = 2) -> None:
        """`channel_maps` [I, H, W]: per training image (camera order) 1..N target channel, 0 none, -1 no mask."""
        maps = channel_maps.detach().cpu().long()
        self.pools: List[Tensor] = []
        """Per target with any pixel, [P, 3] long (camera index, y px, x px)."""
        for channel in torch.unique(maps[maps > 0]).tolist():
            marked = (maps == channel).float()[:, None]
            if dilation_px > 0:
                marked = F.max_pool2d(marked, 2 * dilation_px + 1, stride=1, padding=dilation_px)
            self.pools.append(torch.nonzero(marked[:, 0] > 0))

    def __len__(self) -> int:
        return len(self.pools)

    def sample(self, n: int, generator: Optional[torch.Generator] = None) -> Tensor:
        """[n, 3] pixels (camera index, y px, x px): a target drawn uniformly, then one of its pixels uniformly."""
        if not self.pools:
            raise ValueError("target sampling: no target has a masked pixel")
        which = torch.randint(len(self.pools), (n,), generator=generator)
        out = torch.empty(n, 3, dtype=torch.long)
        for k, count in enumerate(torch.bincount(which, minlength=len(self.pools)).tolist()):
            if count:
                pool = self.pools[k]
                out[which == k] = pool[torch.randint(len(pool), (count,), generator=generator)]
        return out

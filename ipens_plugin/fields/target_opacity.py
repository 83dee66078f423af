"""The targets' masks as a training signal for geometry: a masked pixel shows an organ inside the plant's box.

A field fitted to the photos alone may explain a 1-2 px organ with colour far behind it: on a
tall rice plant (issue 21) every grain pixel was rendered from the booth's contracted
background, 13-36 m behind the grain, with in-box opacity 0.01, and the field's density at the
grains stayed 0 with more rays and with samples in the box. Once density is 0 at the grain,
no colour is learned there, and without the colour no density pays off. When the 2D masks
exist before training (`masks`, `sam2`), each ray drawn on a target's mask is told that its
opacity inside the plant's box is 1 (the mask-loss of surface-reconstruction methods, applied
only where a mask says "organ", never to unmasked pixels, which may show organs nobody prompted).
"""

from __future__ import annotations

import torch
from torch import Tensor

TARGET_RAYS_KEY = "ipens_on_target"
"""Batch key of the [R] bool: the ray's pixel lies on some target's mask (set by the datamanager)."""


def target_opacity_loss(box_opacity: Tensor, on_target: Tensor, min_opacity: float = 1e-4) -> Tensor:
    """Mean over all rays of -log(in-box opacity) on the rays whose pixel a target's mask marks, 0 elsewhere.

    `box_opacity` [R] is each ray's rendering weight inside the plant's box (`in_box_opacity`), `on_target`
    [R] bool. Averaging over all rays keeps the loss's weight proportional to how many masked rays the
    batch holds.
    """
    penalty = -torch.log(box_opacity.clamp(min_opacity, 1.0))
    return (penalty * on_target.to(penalty.dtype)).mean()

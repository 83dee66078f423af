"""nerfstudio's Adam config with torch's fused Adam kernel.

torch's default (foreach) Adam makes about six passes over every parameter tensor per step;
the fused kernel makes one. ipens-lite's 9.5 M field parameters are mostly its 192^3
log-density grid, whose Adam step took 21.6 ms with the default and 2.8 ms fused on an
Intel Xeon (2 cores). The update is the same Adam; the fused kernel runs on CPU and CUDA.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Type

import torch
from nerfstudio.engine.optimizers import AdamOptimizerConfig


@dataclass
class FusedAdamOptimizerConfig(AdamOptimizerConfig):
    """Adam with `fused=True`."""

    _target: Type = field(default_factory=lambda: torch.optim.Adam)
    fused: bool = True
    """torch's single-kernel Adam step (False: torch's default implementation)."""

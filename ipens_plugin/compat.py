"""Work-arounds that let stock nerfstudio 1.1.x run offline, on a CPU and on torch >= 2.6.

Each one is small and named for the problem it solves, so it can be dropped when
nerfstudio fixes the problem upstream.
"""

from __future__ import annotations

import contextlib
from typing import Iterator

import torch
from torch import nn


def default_device_type() -> str:
    """'cuda' where a CUDA device exists, else 'cpu' (nerfstudio's default is always 'cuda')."""
    return "cuda" if torch.cuda.is_available() else "cpu"


def flush_denormals() -> None:
    """Treat float values below ~1e-38 as zero on the CPU.

    As a field sharpens, transmittances and their gradients underflow into denormal
    floats, which x86 CPUs process up to 100x slower: measured here, an ipens-lite step
    went from 0.17 s to 1.5 s of CPU time within 100 steps. No rendering quantity needs
    those values. GPUs are unaffected. Threads inherit the mode from the thread that
    creates them, so call this before torch's first parallel operation.
    """
    torch.set_flush_denormal(True)


def allow_nerfstudio_checkpoints() -> None:
    """Let `torch.load(..., weights_only=True)` (the default since torch 2.6) read nerfstudio checkpoints.

    nerfstudio 1.1 calls `torch.load(path, map_location="cpu")` in the trainer,
    `ns-viewer` and `ns-export`. Its checkpoints hold tensors, plain containers and the
    numpy scalars some optimisers and schedulers store; registering those numpy types
    as safe keeps the secure loader on instead of turning it off.
    """
    import numpy as np

    safe = [np.dtype, np.ndarray, np.core.multiarray.scalar, np.core.multiarray._reconstruct]
    safe += [type(np.dtype(name)) for name in ("float32", "float64", "int32", "int64", "bool")]
    torch.serialization.add_safe_globals(safe)


class UnavailableLPIPS(nn.Module):
    """Stands in for torchmetrics' LPIPS, whose AlexNet weights would be downloaded at start-up."""

    def __init__(self, **_: object) -> None:
        super().__init__()

    def forward(self, *_: torch.Tensor) -> torch.Tensor:
        return torch.tensor(float("nan"))


@contextlib.contextmanager
def no_lpips_download() -> Iterator[None]:
    """Build nerfacto without fetching AlexNet weights: LPIPS becomes unavailable (NaN, dropped from metrics)."""
    import torchmetrics.image.lpip as lpip_module

    original = lpip_module.LearnedPerceptualImagePatchSimilarity
    lpip_module.LearnedPerceptualImagePatchSimilarity = UnavailableLPIPS  # type: ignore[misc]
    try:
        yield
    finally:
        lpip_module.LearnedPerceptualImagePatchSimilarity = original  # type: ignore[misc]

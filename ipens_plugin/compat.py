"""Work-arounds that let stock nerfstudio 1.1.x run offline, on a CPU and on torch >= 2.6.

Each one is small and named for the problem it solves, so it can be dropped when
nerfstudio fixes the problem upstream.
"""

from __future__ import annotations

import contextlib
import inspect
import sys
import types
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


def frame_walk_stack() -> list[inspect.FrameInfo]:
    """`inspect.stack()` without looking up source: each frame's code file name, line and function.

    `inspect.stack()` resolves every frame's source file, which for the import machinery's
    frozen frames means a scan of all of `sys.modules`, per frame, per call. No source lines
    are read (nerfstudio's stubs call it without arguments and read only `function`).
    """
    frame, out = sys._getframe(1), []
    while frame is not None:
        code = frame.f_code
        out.append(inspect.FrameInfo(frame, code.co_filename, frame.f_lineno, code.co_name, None, None))
        frame = frame.f_back
    return out


def fast_external_method_stubs() -> None:
    """Make nerfstudio's start-up build its "install me" stubs without resolving source files.

    Importing nerfstudio's method configs (every ns-train, ns-export, ns-viewer) builds one stub
    config per known external method (26 in 1.1.x), and each stub calls `inspect.stack()` only
    to read which function built it. Measured on 2 cores while a training ran beside it:
    importing nerfstudio's exporter took 26-35 s, 13-15 s with the stubs reading the stack by
    a frame walk (benchmarks/bench_checks.py prints the figures for ns-train). Run before nerfstudio's
    method configs finish importing: nerfstudio loads the `nerfstudio.method_configs` entry
    points (this plugin's methods) before it builds the stubs.
    """
    from nerfstudio.configs import external_methods

    external_methods.inspect = types.SimpleNamespace(stack=frame_walk_stack)  # type: ignore[assignment]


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

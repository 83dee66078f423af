"""Process-wide settings of IPENS's commands, applied when the package is first imported.

- Third-party deprecation warnings are silenced: nerfstudio 1.1 on torch 2.x warns on every
  camera ray batch (non-tuple indexing), at every import (`torch.cuda.amp.custom_fwd`) and
  at trainer set-up, which buried IPENS's own messages. Only warnings attributed to
  nerfstudio's and torch's own modules with these deprecation texts are dropped; IPENS's
  warnings and every other warning still show.
- OpenMP threads spin for at most 10 000 iterations before they sleep (`GOMP_SPINCOUNT`,
  unless set, when torch is not yet loaded). With libgomp's default spin, a 2-thread torch
  process that shares its 2 cores with any other busy process slows down 10-30x: ipens-lite
  steps of 0.13 s took 2.8-3.2 s beside one other busy process, and a depth-refinement frame
  0.6 s took 27 s (Intel Xeon, 2 cores). With the short spin the step took 0.33 s there and
  0.15 s on the quiet machine (a passive wait: 0.22 and 0.18 s).
- glibc's malloc keeps freed memory instead of handing it back to the kernel (blocks up to
  32 MiB from the heap, up to 1 GiB of free heap kept), unless the user set malloc's own
  tunables. By default it returns large blocks and trims the heap, and a training step's
  fresh tensors (the lookups' buffers, the 192^3 grid's gradient) are then mapped in again,
  page by page: 2.2 M page faults in a process of 340 ipens-lite steps, 7.3 s of system
  time, against 0.31 M and 2.9 s kept (user time the same; AMD EPYC, 2 cores); the heap
  stays ~130 MB larger.

And one scoped setting, `ieee_floats`: SciPy's numerics run with the CPU's default floating-point mode, denormals
kept, in processes whose training turned on flush-to-zero (`compat.flush_denormals`).

`ns-train` imports nerfstudio and torch before it loads this plugin, too late for both, so
`scripts/setup_env.sh` installs `ipens_runtime.pth` into the environment: Python's site module
imports this module at every start-up, before any script (docs/cpu.md). The trial runner also
sets the spin in its workers' environment, which may have been installed another way.
"""

from __future__ import annotations

import ctypes
import os
import sys
import warnings
from contextlib import contextmanager
from functools import lru_cache
from typing import Iterator, Optional

THIRD_PARTY_DEPRECATIONS = (
    (FutureWarning, r"`torch\.cuda\.amp\.", r"nerfstudio\."),
    (FutureWarning, r"`torch\.jit\.script` is deprecated", r"torch\."),
    (UserWarning, r"Using a non-tuple sequence for multidimensional indexing", r"nerfstudio\."),
    (UserWarning, r"This DataLoader will create \d+ worker processes", r"torch\.utils\.data"),
    (UserWarning, r"Converting a tensor with requires_grad=True to a scalar", r"nerfstudio\."),
)
"""(category, message regex, module regex) of the warnings dropped."""
OPENMP_SPIN_COUNT = "10000"
MALLOC_MMAP_THRESHOLD_BYTES = 32 << 20
"""Blocks up to this size come from the heap (glibc's largest allowed threshold)."""
MALLOC_TRIM_THRESHOLD_BYTES = 1 << 30
"""Free memory at the top of the heap is kept up to this much."""
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3
"""mallopt's parameter numbers (malloc.h)."""


def keep_freed_memory() -> bool:
    """Set glibc malloc's thresholds above; False where there is no glibc or the user tuned malloc already."""
    tuned = any(name.startswith("MALLOC_") and name.endswith("_") for name in os.environ)
    if tuned or "glibc.malloc" in os.environ.get("GLIBC_TUNABLES", "") or not sys.platform.startswith("linux"):
        return False
    try:
        mallopt = ctypes.CDLL("libc.so.6").mallopt
    except (OSError, AttributeError):  # musl and other C libraries
        return False
    return bool(mallopt(_M_MMAP_THRESHOLD, MALLOC_MMAP_THRESHOLD_BYTES)) and bool(
        mallopt(_M_TRIM_THRESHOLD, MALLOC_TRIM_THRESHOLD_BYTES))


def apply() -> None:
    """Silence the third-party deprecations above, shorten OpenMP's spin, keep freed memory."""
    for category, message, module in THIRD_PARTY_DEPRECATIONS:
        warnings.filterwarnings("ignore", message=message, category=category, module=module)
    if "torch" not in sys.modules:
        os.environ.setdefault("GOMP_SPINCOUNT", OPENMP_SPIN_COUNT)
    keep_freed_memory()


_FE_DFL_ENV = ctypes.c_void_p(-1)
"""glibc's FE_DFL_ENV: the default floating-point environment (round to nearest, nothing trapped, denormals kept)."""
FENV_BYTES = 64
"""Room for a saved fenv_t (28 bytes on x86-64: the x87 state and MXCSR; 8 on aarch64)."""


@lru_cache(maxsize=1)
def _libm() -> Optional[ctypes.CDLL]:
    """glibc's maths library, where fegetenv and fesetenv live; None elsewhere. Loaded once: `ieee_floats` wraps
    every organ's trait row."""
    if not sys.platform.startswith("linux"):
        return None
    try:
        libm = ctypes.CDLL("libm.so.6")
    except OSError:
        return None
    return libm if hasattr(libm, "fegetenv") and hasattr(libm, "fesetenv") else None


@contextmanager
def ieee_floats() -> Iterator[None]:
    """Run the block in the CPU's default floating-point mode (denormals kept); the caller's mode comes back after.

    IPENS turns on flush-to-zero for every thread of a process that imports its trainer (`compat.flush_denormals`:
    ns-train, ns-export, ns-viewer), and SciPy's k-d tree does not work without denormals: there, building a
    `cKDTree` of a flat leaf's points (z = 0) recursed until the stack overflowed and the process died of a
    segmentation fault; the same build takes milliseconds with denormals kept. The trait table and the weight-free
    growth, IPENS's SciPy stages, run inside this. The mode is per thread: it covers the calling thread and the
    threads SciPy starts from it. Usable as a decorator. Linux (glibc) only; elsewhere it changes nothing.
    """
    libm = _libm()
    saved = ctypes.create_string_buffer(FENV_BYTES)
    if libm is None or libm.fegetenv(saved) != 0:
        yield
        return
    libm.fesetenv(_FE_DFL_ENV)
    try:
        yield
    finally:
        libm.fesetenv(saved)

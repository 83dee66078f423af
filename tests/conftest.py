"""Every test runs in the CPU's default floating-point mode, as IPENS's SciPy stages do.

Collecting the suite imports the trainer, which turns on flush-to-zero for the process (`compat.flush_denormals`),
and SciPy's k-d tree does not work without denormals. The stages' entry points run inside `runtime.ieee_floats`
(tests/test_runtime.py checks that), but many tests call the math below them directly, and whether flush-to-zero
was still on then depended on the order of the tests (onnxruntime's sessions turn it off on their thread): a
parallel run's worker that started with the trait tests died in cKDTree.
"""

from typing import Iterator

import pytest

from ipens_plugin.runtime import ieee_floats


@pytest.fixture(autouse=True)
def _default_float_mode() -> Iterator[None]:
    with ieee_floats():
        yield

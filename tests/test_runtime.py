"""IPENS's process settings (ipens_plugin/runtime.py) reach commands that import torch before the plugin."""

import os
import subprocess

from command_helpers import BIN


def _bare_environment() -> dict:
    """This environment without the settings a shell might already hold."""
    return {k: v for k, v in os.environ.items() if k not in ("GOMP_SPINCOUNT", "PYTHONWARNINGS")}


def test_ns_train_starts_without_third_party_deprecation_notices():
    """nerfstudio's imports set off torch's FutureWarnings before `ns-train` loads the plugin; start-up silences them."""
    started = subprocess.run([str(BIN / "ns-train"), "ipens-lite", "--help"], capture_output=True, text=True,
                             env=_bare_environment(), stdin=subprocess.DEVNULL, timeout=300)
    assert started.returncode == 0, started.stderr[-2000:]
    assert "ipens-lite" in started.stdout
    assert "Warning" not in started.stderr, started.stderr[-2000:]


def test_every_python_of_the_environment_gets_the_short_openmp_spin_and_keeps_other_warnings():
    probe = ("import os, warnings; print(os.environ.get('GOMP_SPINCOUNT'));"
             "warnings.warn('an IPENS notice', UserWarning);"
             "warnings.warn('`torch.jit.script` is deprecated elsewhere', FutureWarning)")
    started = subprocess.run([str(BIN / "python"), "-c", probe], capture_output=True, text=True,
                             env=_bare_environment(), timeout=120)
    assert started.returncode == 0, started.stderr
    assert started.stdout.split() == ["10000"]
    assert "an IPENS notice" in started.stderr
    # only torch's and nerfstudio's own modules are silenced: the same text raised from a script still shows
    assert "is deprecated elsewhere" in started.stderr


_FAULTS_PROBE = """
import resource
def faults_of_rounds(rounds=10):
    blocks = [bytearray(6 << 20) for _ in range(6)]  # warm-up: the heap grows once
    del blocks
    start = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    for _ in range(rounds):
        blocks = [bytearray(6 << 20) for _ in range(6)]
        del blocks
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt - start
print(faults_of_rounds())
"""


def test_every_python_of_the_environment_keeps_freed_memory_instead_of_mapping_it_again():
    """Six 6 MiB blocks allocated and freed ten times: glibc's default trims the heap each round and maps the
    pages in again (~9 000 faults a round); with the start-up setting the freed heap is reused."""
    def faults(*flags: str) -> int:
        run = subprocess.run([str(BIN / "python"), *flags, "-c", _FAULTS_PROBE], capture_output=True, text=True,
                             env=_bare_environment(), timeout=120)
        assert run.returncode == 0, run.stderr
        return int(run.stdout)

    kept, bare = faults(), faults("-S")  # -S: no site module, so no ipens_runtime.pth
    assert bare > 10 * 9_000 * 0.5, bare
    assert kept < bare / 20, (kept, bare)


def test_malloc_tuned_by_the_user_is_left_alone(monkeypatch):
    from ipens_plugin.runtime import keep_freed_memory

    monkeypatch.setenv("MALLOC_TRIM_THRESHOLD_", "65536")
    assert not keep_freed_memory()
    monkeypatch.delenv("MALLOC_TRIM_THRESHOLD_")
    monkeypatch.setenv("GLIBC_TUNABLES", "glibc.malloc.trim_threshold=65536")
    assert not keep_freed_memory()


_FLAT_LEAF_AFTER_TRAINER = """
import threading

import numpy as np
import ipens_plugin.trainer  # turns on flush-to-zero, as in ns-train, ns-export and ns-viewer
from ipens_plugin.runtime import ieee_floats
from ipens_plugin.traits import table
from ipens_plugin.traits.table import compute_traits

tiny = np.array([1e-310])
kept = lambda: bool((tiny * 1.0)[0] != 0)  # a denormal survives only with denormals kept
before = kept()
with ieee_floats():
    inside = kept()
rng = np.random.default_rng(0)
sheet = np.stack([rng.random(4000) * 10, rng.random(4000) - 0.5, np.zeros(4000)], 1)  # 10 x 1 cm, z = 0
leaf = np.vstack([sheet, [[5.0, 0.0, 3.0], [2.0, 4.0, -2.0]]])
row = compute_traits(leaf, "leaf", "cm")
# the plant's table measures its organs on a thread pool (OMP_NUM_THREADS=2 here): its threads keep the default mode
modes = []
def spy(*args, **kwargs):
    modes.append((threading.current_thread() is not threading.main_thread(), kept()))
    return compute_traits(*args, **kwargs)
table.compute_traits = spy
rows = table.traits_rows(np.vstack([leaf, leaf + [0.0, 5.0, 0.0]]), np.repeat([1, 2], len(leaf)),
                         {1: "leaf", 2: "leaf"}, "cm", progress=False)
assert modes and all(in_pool and mode for in_pool, mode in modes), modes
print(before, inside, kept(), row["area"], rows[0]["area"], rows[1]["area"])
"""


def test_traits_run_with_denormals_in_a_process_that_flushes_them():
    """The trainer's import turns on flush-to-zero; SciPy's k-d tree then recursed until a segmentation fault on a
    flat leaf's points. The trait table runs in the default mode, on its threads too, and leaves the caller's mode as it
    found it."""
    run = subprocess.run([str(BIN / "python"), "-c", _FLAT_LEAF_AFTER_TRAINER], capture_output=True, text=True,
                         env={**_bare_environment(), "OMP_NUM_THREADS": "2"}, timeout=300)
    assert run.returncode == 0, f"exit code {run.returncode}: {run.stderr[-2000:]}"
    before, inside, after, *areas = run.stdout.split()
    assert (before, inside, after) == ("False", "True", "False")
    assert all(abs(float(area) - 10.0) < 0.5 for area in areas)

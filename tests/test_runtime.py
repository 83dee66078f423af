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

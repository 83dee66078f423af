"""Running the installed commands (ns-train, ns-export, ipens-*) from tests, as a user's shell would."""

import subprocess
import sys
from pathlib import Path

BIN = Path(sys.executable).parent
"""The venv's bin folder: the console scripts of the package under test."""


def run_ok(args, cwd, timeout: float = 900) -> subprocess.CompletedProcess:
    """Run `args` (a command of BIN and its arguments) in `cwd`; fail the test with its output if it fails."""
    result = subprocess.run([str(BIN / args[0]), *args[1:]], cwd=cwd, capture_output=True, text=True, timeout=timeout)
    assert result.returncode == 0, f"{args[0]} failed:\n{result.stdout[-3000:]}\n{result.stderr[-3000:]}"
    return result

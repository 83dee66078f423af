#!/usr/bin/env bash
# The test suite, as CI runs it: sets up .venv (with chromium for the browser test and SLURM for the
# trial's), then pytest in two processes (pytest-xdist; docs/DEVELOPING.md).
set -euo pipefail
cd "$(dirname "$0")/.."
IPENS_WITH_BROWSER=1 IPENS_WITH_SLURM=1 bash scripts/setup_env.sh
exec .venv/bin/python -m pytest -q -p no:cacheprovider -n 2 --dist loadfile --durations=25 tests "$@"

#!/usr/bin/env bash
# Creates .venv in the repository root if absent and installs IPENS with everything it needs,
# system libraries included, at the versions in requirements/ (requirements/lock.txt comes from
# `bash scripts/lock_env.sh`). Safe to run again: it only reinstalls when pyproject.toml, this
# script or a file in requirements/ changed. IPENS_WITH_BROWSER=1 also installs Debian's chromium
# for the browser test, IPENS_WITH_SLURM=1 Debian's slurm-wlm and munge for the SLURM test.
set -euo pipefail
cd "$(dirname "$0")/.."

apt_packages=(libusb-1.0-0)
if [ "${IPENS_WITH_BROWSER:-0}" = 1 ]; then apt_packages+=(chromium); fi
# The one-node SLURM that tests/test_trial_slurm.py starts on 127.0.0.1.
if [ "${IPENS_WITH_SLURM:-0}" = 1 ]; then apt_packages+=(slurm-wlm munge); fi
missing=()
for package in "${apt_packages[@]}"; do
  dpkg -s "$package" >/dev/null 2>&1 || missing+=("$package")
done
if [ ${#missing[@]} -gt 0 ]; then
  sudo=""
  [ "$(id -u)" = 0 ] || sudo="sudo"
  echo "setup: installing system packages: ${missing[*]}"
  $sudo apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -qq "${missing[@]}" >/dev/null
fi

[ -x .venv/bin/python ] || python3 -m venv .venv
stamp=.venv/.ipens-installed
wanted=$(cat pyproject.toml scripts/setup_env.sh requirements/*.txt | sha256sum | cut -c1-16)
if [ "$(cat "$stamp" 2>/dev/null)" != "$wanted" ]; then
  echo "setup: installing Python packages into .venv (first run takes a few minutes)"
  # This machine's pip config may name local mirrors that lack most projects; pip then warns
  # once per project and index. Only that warning is dropped; errors and other warnings show.
  # --no-compile: pip compiles .pyc one file at a time; compileall below uses every core.
  pip_install() {
    .venv/bin/python -m pip install -q --no-compile "$@" 2>&1 |
      { grep -v "^ *WARNING: Location 'file://.*' is ignored" || true; }
  }
  # The locked pip and setuptools (setuptools builds sam2 and IPENS below, without isolation).
  # shellcheck disable=SC2046  # one requirement per line of the lock
  pip_install $(grep -E '^(pip|setuptools)==' requirements/lock.txt)
  # One torch for everything: this build first, then packages that accept it.
  # shellcheck disable=SC2086  # the spec is a list of requirements
  pip_install ${IPENS_TORCH_SPEC:--r requirements/torch.txt}
  # sam2's own requirements would pull another torch, and so would an isolated build of its
  # sdist (it needs torch to build): build it against the torch above; its needs are in the lock.
  SAM2_BUILD_CUDA=0 pip_install --no-deps --no-build-isolation -r requirements/sam2.txt
  # Every other package at its locked version (bash scripts/lock_env.sh regenerates the lock),
  # so pip's resolver has nothing to search; the torch installed above satisfies them.
  pip_install -r requirements/lock.txt
  # IPENS itself, not in the lock; built with the locked setuptools, whose editable build warns at length
  # (BuildBackendWarning: a folder named like the package may shadow it) on every install: silenced here only.
  PYTHONWARNINGS=ignore pip_install --no-deps --no-build-isolation -e .
  # The .pyc files pip skipped (imports cannot be relied on to write them: PYTHONDONTWRITEBYTECODE
  # is common). Some packages ship files that are not meant to compile, hence -qq and || true.
  .venv/bin/python -m compileall -qq -j 0 .venv/lib >/dev/null || true
  echo "$wanted" > "$stamp"
fi

# Every Python process of .venv applies IPENS's process settings (ipens_plugin/runtime.py) at start-up: `ns-train`
# imports nerfstudio and torch before it loads this plugin, too late for the OpenMP spin and for the deprecation
# notices nerfstudio's imports set off. A .pth line is run by Python's site module before any script.
site_packages=$(.venv/bin/python -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')
echo "import ipens_plugin.runtime" > "$site_packages/ipens_runtime.pth"

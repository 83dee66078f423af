#!/usr/bin/env bash
# Creates .venv in the repository root if absent and installs IPENS with everything it needs,
# system libraries included. Safe to run again: it only reinstalls when pyproject.toml or this
# script changed. IPENS_WITH_BROWSER=1 also installs Debian's chromium for the browser test.
set -euo pipefail
cd "$(dirname "$0")/.."

apt_packages=(libusb-1.0-0)
if [ "${IPENS_WITH_BROWSER:-0}" = 1 ]; then apt_packages+=(chromium); fi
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
wanted=$(cat pyproject.toml scripts/setup_env.sh | sha256sum | cut -c1-16)
if [ "$(cat "$stamp" 2>/dev/null)" != "$wanted" ]; then
  echo "setup: installing Python packages into .venv (first run takes a few minutes)"
  .venv/bin/python -m pip install -q --upgrade pip
  # One torch for everything: this build first, then packages that accept it.
  # shellcheck disable=SC2086  # the spec is a list of requirements
  .venv/bin/python -m pip install -q ${IPENS_TORCH_SPEC:-torch==2.14.1 torchvision==0.29.1}
  # sam2's own requirements would pull another torch; its real needs are in pyproject.toml.
  SAM2_BUILD_CUDA=0 .venv/bin/python -m pip install -q --no-deps "sam2==1.1.0"
  .venv/bin/python -m pip install -q -e ".[dev]"
  echo "$wanted" > "$stamp"
fi

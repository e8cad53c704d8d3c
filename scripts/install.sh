#!/usr/bin/env bash
# Install arl_wrappers with every extra and the system packages its tests need.
#
#   bash scripts/install.sh            # everything (extras all + test)
#   ARL_EXTRAS=sb3 bash scripts/install.sh   # only some extras
#
# torch is installed first as torch==2.13.0 (a CPU build that this project's machines
# keep on disk); pyproject.toml itself keeps a range, so a GPU user's own build stays.
set -euo pipefail
cd "$(dirname "$0")/.."

extras="${ARL_EXTRAS:-all,test}"
apt_packages=(libosmesa6 chromium)   # MuJoCo's headless renderer (MUJOCO_GL=osmesa); the rating-page browser test

if command -v apt-get >/dev/null 2>&1 && [ "$(id -u)" = "0" ]; then
  missing=()
  for p in "${apt_packages[@]}"; do
    dpkg -s "$p" >/dev/null 2>&1 || missing+=("$p")
  done
  if [ "${#missing[@]}" -gt 0 ]; then
    apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${missing[@]}" >/dev/null
  fi
else
  echo "install.sh: not root or no apt-get; install ${apt_packages[*]} yourself for rendering" >&2
fi

python -m pip install -q --upgrade pip
python -m pip install -q "torch==2.13.0"
python -m pip install -q -e ".[${extras}]"

#!/usr/bin/env bash
# Create benchmarks/peers/.venv: HumanCompatibleAI `imitation` 1.0.1 in its own
# virtualenv (it pins stable-baselines3~=2.2.1 and gymnasium~=0.29, which cannot share
# arl_wrappers' environment: SB3 2.9 / gymnasium 1.4).
#
# Works from a clean machine with Python 3.11 and access to PyPI. Idempotent: when the
# venv already imports imitation 1.0.1 and Reacher-v4 steps, it does nothing
# (FORCE=1 rebuilds it). Nothing of imitation is vendored.
#
# torch is installed FIRST and pinned (torch==2.13.0, a CPU wheel on these machines'
# disk); every later pip call gets it as a constraint, so pip can never swap in another
# (several-GB CUDA) torch build.
#
# Usage: bash benchmarks/peers/setup_imitation.sh
set -euo pipefail

HERE="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
VENV="$HERE/.venv"
PY="$VENV/bin/python"
PYTHON="${PYTHON:-python3}"
TORCH_VERSION="2.13.0"
# gymnasium 0.29.1 uses the `mujoco` bindings' >=2.3.3,<3 API (mujoco.MjModel,
# mjr_*); mujoco 2.3.7 is the last 2.x release, has cp311 manylinux wheels, and runs
# Reacher-v4 (checked by this script below).
MUJOCO_VERSION="2.3.7"

check() {
    [ -x "$PY" ] || return 1
    "$PY" - <<'EOF' >/dev/null 2>&1
import gymnasium as gym
import imitation
import torch

assert imitation.__version__ == "1.0.1", imitation.__version__
assert torch.__version__.startswith("2.13.0"), torch.__version__
env = gym.make("Reacher-v4")
env.reset(seed=0)
for _ in range(60):
    env.step(env.action_space.sample())
gym.make("Pendulum-v1").reset(seed=0)
EOF
}

if [ "${FORCE:-0}" != "1" ] && check; then
    echo "setup_imitation: $VENV already works (imitation 1.0.1, Reacher-v4 steps); skipping"
    exit 0
fi

echo "setup_imitation: creating $VENV"
rm -rf "$VENV"
"$PYTHON" -m venv "$VENV"
"$PY" -m pip install -U pip
"$PY" -m pip install "torch==$TORCH_VERSION"
CONSTRAINTS="$VENV/torch-constraint.txt"
echo "torch==$TORCH_VERSION" > "$CONSTRAINTS"
"$PY" -m pip install -c "$CONSTRAINTS" \
    "imitation==1.0.1" "gymnasium[mujoco]~=0.29.1" "mujoco==$MUJOCO_VERSION"

if check; then
    "$PY" - <<'EOF'
import gymnasium, imitation, mujoco, stable_baselines3, torch
print(
    f"setup_imitation: ok — imitation {imitation.__version__}, SB3 {stable_baselines3.__version__}, "
    f"gymnasium {gymnasium.__version__}, mujoco {mujoco.__version__}, torch {torch.__version__}"
)
EOF
else
    echo "setup_imitation: the venv was built but the check failed; details:" >&2
    "$PY" -c "import imitation, gymnasium as gym; e = gym.make('Reacher-v4'); e.reset(seed=0); e.step(e.action_space.sample())"
    exit 1
fi

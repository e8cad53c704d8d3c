#!/usr/bin/env bash
# The GP, EPD and step-model benchmarks on CUDA, one after the other; prints their tables
# (markdown) for BENCHMARKS.md. Run from anywhere:
#
#   bash benchmarks/gpu.sh                 # on a machine with a CUDA GPU
#   ARL_DEVICE=cpu ARL_QUICK=1 bash benchmarks/gpu.sh   # a small smoke run of this script
#
# Every benchmark takes --device; float64 throughout, as the library computes.
set -euo pipefail
cd "$(dirname "$0")/.."
device="${ARL_DEVICE:-cuda}"
quick="${ARL_QUICK:-0}"

if [ "$device" = "cuda" ]; then
  python -c 'import sys, torch; sys.exit(0 if torch.cuda.is_available() else 1)' || {
    echo "gpu.sh: torch sees no CUDA device (set ARL_DEVICE=cpu to run on the CPU)" >&2
    exit 2
  }
  gpu="$(python -c 'import torch; print(torch.cuda.get_device_name(0))')"
else
  gpu="none (device $device)"
fi

if [ "$quick" = "1" ]; then
  scale=(--n-ratings 600 --n-predict 5000 --n-inducing 64 --repeats 1 --love false --keops false)
  gp=(--n-ratings 50 200 --n-predict 10000 --repeats 1)
  epd=(--n-candidates 200 --n-ratings 50 --repeats 1 --naive-budget 1 --large-n 0)
  step=(--quick true)
else
  scale=(--keops false)
  gp=()
  epd=()
  step=()
fi

echo "# Benchmarks on $gpu — $(date -u +%Y-%m-%d), torch $(python -c 'import torch; print(torch.__version__)')"
echo
echo "## GP at scale (bench_scale)"
python -m benchmarks.speed.bench_scale --device "$device" "${scale[@]}"
echo
echo "## GP fit and predict (bench_gp)"
python -m benchmarks.speed.bench_gp --device "$device" "${gp[@]}"
echo
echo "## EPD (bench_epd)"
python -m benchmarks.speed.bench_epd --device "$device" "${epd[@]}"
echo
echo "## StepRewardModel (bench_step_model)"
python -m benchmarks.speed.bench_step_model --device "$device" "${step[@]}"

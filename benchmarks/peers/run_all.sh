#!/usr/bin/env bash
# The whole peer comparison of issue 9 in one command, from the repository root:
#
#   bash benchmarks/peers/run_all.sh
#
# 1. creates benchmarks/peers/.venv with imitation 1.0.1 (setup_imitation.sh; skipped
#    when it already works);
# 2. runs every (task, arm, seed) — imitation at 50/200/1000 comparisons in that venv,
#    ours (EPD, PI), PPO on the true reward and a random policy in the main Python —
#    at most JOBS (default 2) at a time, torch on one thread each; each run writes
#    one JSON row to benchmarks/peers/out/ and its log to benchmarks/peers/out/logs/;
#    a run whose row already exists is skipped (RERUN=1 reruns everything);
# 3. aggregates: benchmarks/peers/results.csv, RESULTS.md, peers.png.
#
# Environment: SEEDS (default "0 1 2"), TASKS (default "pendulum reacher"),
# JOBS (default 2), PYTHON (main interpreter, default python), ARMS (our arms, default
# "step-user step-flat sac-step-user pi epd true initial random"; see run_ours.py),
# IMITATION (default 1; 0 skips imitation's arms).
set -euo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)"
cd "$ROOT"
PEERS=benchmarks/peers
OUT="$PEERS/out"
SEEDS="${SEEDS:-0 1 2}"
TASKS="${TASKS:-pendulum reacher}"
JOBS="${JOBS:-2}"
ARMS="${ARMS:-step-user step-flat sac-step-user pi epd true initial random}"
PYTHON="${PYTHON:-python}"
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1

bash "$PEERS/setup_imitation.sh"
mkdir -p "$OUT/logs"

# one line per run: "<row file> <command>"; the slowest first so the pairs balance
jobs_file="$OUT/logs/jobs.txt"
: > "$jobs_file"
for task in $TASKS; do
    for seed in $SEEDS; do
        for c in $([ "${IMITATION:-1}" = 1 ] && echo 1000 200 50); do
            echo "imitation_${task}_c${c}_s${seed}.json $PEERS/.venv/bin/python -m" \
                "benchmarks.peers.run_imitation --task $task --comparisons $c --seed $seed" \
                >> "$jobs_file"
        done
        for arm in $ARMS; do
            case "$task/$arm" in  # the SAC arms and the default-feature arm: Pendulum only
                reacher/sac-*|reacher/step-flat) continue ;;
            esac
            echo "ours_${task}_${arm}_s${seed}.json $PYTHON -m benchmarks.peers.run_ours" \
                "--task $task --arm $arm --seed $seed" >> "$jobs_file"
        done
    done
done

run_one() {
    local row="$1"
    shift
    if [ "${RERUN:-0}" != "1" ] && [ -f "$OUT/$row" ]; then
        echo "skip $row (exists)"
        return 0
    fi
    local log="$OUT/logs/${row%.json}.log"
    local t0=$SECONDS
    if "$@" > "$log" 2>&1; then
        echo "done $row in $((SECONDS - t0)) s"
    else
        echo "FAILED $row (see $log)"
    fi
}
export -f run_one
export OUT RERUN

start=$SECONDS
xargs -P "$JOBS" -L 1 bash -c 'run_one "$@"' _ < "$jobs_file"
wall=$((SECONDS - start))
echo "all runs: $wall s wall"

"$PYTHON" -m benchmarks.peers.aggregate --total-wall-s "$wall" \
    --machine "${MACHINE:-$(getconf _NPROCESSORS_ONLN) CPU cores ($(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2 | xargs)), $(($(grep MemTotal /proc/meminfo | awk '{print $2}') / 1048576)) GiB RAM, no GPU, shared with other work}"

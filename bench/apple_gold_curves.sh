#!/usr/bin/env bash
# Learning curves on Apple-Gold (original structure, random initial location): DTSIL against
# PPO and PPO+SIL, each over the same seeds and the same budget. Each run is one process on one
# torch thread; JOBS of them run side by side (default 2, one per core), DTSIL first. Run
# directories go to runs/apple_gold/; as each run ends its metrics and config are copied to
# bench/results/apple_gold/, and RUNS.txt records the commit, whether the tree was clean, and
# when each run started and finished. At the end the figures and the reach tables are drawn.
#
#   bash bench/apple_gold_curves.sh            # all runs, then figures
#   bash bench/apple_gold_curves.sh figures    # figures only, from finished runs
#
# Environment: STEPS (default 1e7, every method), SEEDS (default "0 1 2"), ALGOS (default
# "dtsil ppo ppo_sil"), JOBS (default 2).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=.venv/bin/python
RUNS=runs/apple_gold
OUT=bench/results/apple_gold
STEPS=${STEPS:-1e7}
SEEDS=${SEEDS:-0 1 2}
ALGOS=${ALGOS:-dtsil ppo ppo_sil}
JOBS=${JOBS:-2}
mkdir -p "$RUNS" "$OUT"

one_run() {  # algo seed
    local algo=$1 seed=$2 name="$1_s$2"
    echo "$name started $(date -u +%FT%TZ)" >> "$OUT/RUNS.txt"
    $PY -m hdtsil.train --tasks apple_gold --algo "$algo" --steps "$STEPS" --seed "$seed" \
        --out "$RUNS/$name" --no-progress --log_every 2 > "$RUNS/$name.log" 2>&1
    mkdir -p "$OUT/$name"
    cp "$RUNS/$name/config.json" "$RUNS/$name/metrics.csv" "$OUT/$name/"
    echo "$name finished $(date -u +%FT%TZ)" >> "$OUT/RUNS.txt"
}
export -f one_run
export PY RUNS OUT STEPS

if [ "${1:-all}" = "all" ]; then
    dirty=$(git status --porcelain --untracked-files=no | wc -l)
    {
        echo "commit $(git rev-parse HEAD) clean=$([ "$dirty" = 0 ] && echo true || echo false)"
        echo "command: STEPS=$STEPS SEEDS=\"$SEEDS\" ALGOS=\"$ALGOS\" JOBS=$JOBS bash bench/apple_gold_curves.sh"
        echo "started $(date -u +%FT%TZ) on $(nproc) cores, $JOBS runs at a time"
    } > "$OUT/RUNS.txt"
    for algo in $ALGOS; do for seed in $SEEDS; do echo "$algo $seed"; done; done |
        xargs -P "$JOBS" -L 1 bash -c 'one_run "$0" "$1"'
    echo "finished $(date -u +%FT%TZ)" >> "$OUT/RUNS.txt"
fi

$PY -m evaluation curves "$OUT"/*/ --out "$OUT/curves.png"
$PY -m evaluation reach "$OUT"/*/ --metric avg_reward --threshold 8.4 --last 1e6 | tee "$OUT/reach.txt"
$PY -m evaluation reach "$OUT"/*/ --metric avg_exploit_reward --threshold 8.4 --last 1e6 \
    | tee "$OUT/reach_exploit.txt"
if [ -d "$RUNS/dtsil_s0" ]; then
    $PY -m evaluation trajectories "$RUNS/dtsil_s0" --out "$OUT/buffer_dtsil_s0.png"
fi

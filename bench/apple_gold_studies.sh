#!/usr/bin/env bash
# The paper's Apple-Gold studies (issue: sweeps, faithful baselines, Figure 4, Appendix E, F),
# each one sweep of `python -m hdtsil.sweep` on the local cores (one run per core, one torch
# thread each). Run directories go to runs/studies/<study>/; at the end of each study its runs'
# config.json and metrics.csv, the sweep's summary and curves are copied to
# bench/results/studies/<study>/, and RUNS.txt there records the commit, whether the tree was
# clean, the exact sweep command and when it started and finished.
#
#   bash bench/apple_gold_studies.sh STUDY [STUDY...]
#
# Studies: exp_coef (PPO+EXP bonus coefficient {5,10,20,50}, seed 0), sil_m (PPO+SIL updates
# per PPO update {0.5,1,2}, seed 0; M=4 is the default and its three seeds are in
# bench/results/apple_gold), dtra (DTRA seeds 0-2), exp_seeds (PPO+EXP at EXP_COEF, seeds 0-2).
# Environment: STEPS (default 1e7), EXP_COEF (default 10).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=.venv/bin/python
STEPS=${STEPS:-1e7}
EXP_COEF=${EXP_COEF:-10}
COMMON=(--tasks apple_gold --steps "$STEPS" --num-cpus 2 --threshold 8.4
        --set torch_threads=1 --set tensorboard=false --set log_every=2)

study_args() {
    case $1 in
        exp_coef) echo "--algos ppo_exp --seeds 0 --set exploration.coef=5,10,20,50" ;;
        sil_m) echo "--algos ppo_sil --seeds 0 --set sil.num_updates=0.5,1,2" ;;
        dtra) echo "--algos dtra --seeds 0-2" ;;
        exp_seeds) echo "--algos ppo_exp --seeds 0-2 --set exploration.coef=$EXP_COEF" ;;
        *) echo "unknown study $1" >&2; return 2 ;;
    esac
}

for study in "$@"; do
    args=$(study_args "$study")
    runs=runs/studies/$study
    out=bench/results/studies/$study
    mkdir -p "$runs" "$out"
    dirty=$(git status --porcelain --untracked-files=no | wc -l)
    # shellcheck disable=SC2086
    cmd="$PY -m hdtsil.sweep ${COMMON[*]} $args --out $runs"
    {
        echo "commit $(git rev-parse HEAD) clean=$([ "$dirty" = 0 ] && echo true || echo false)"
        echo "command: $cmd"
        echo "started $(date -u +%FT%TZ) on $(nproc) cores"
    } > "$out/RUNS.txt"
    # shellcheck disable=SC2086
    $PY -m hdtsil.sweep "${COMMON[@]}" $args --out "$runs" || echo "sweep exit $?" >> "$out/RUNS.txt"
    echo "finished $(date -u +%FT%TZ)" >> "$out/RUNS.txt"
    for d in "$runs"/*/; do
        [ -f "$d/metrics.csv" ] || continue
        name=$(basename "$d")
        mkdir -p "$out/$name"
        cp "$d/config.json" "$d/metrics.csv" "$out/$name/"
    done
    cp "$runs"/summary.* "$runs"/curves*.png "$out/" 2>/dev/null || true
done

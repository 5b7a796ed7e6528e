#!/usr/bin/env bash
# The paper's Apple-Gold studies (issue: sweeps, faithful baselines, Figure 4, Appendix E, F),
# each one sweep of `python -m hdtsil.cli.sweep` on the local cores (one run per core, one torch
# thread each). Run directories go to runs/studies/<study>/; at the end of each study its runs'
# config.json and metrics.csv, the sweep's summary and curves are copied to
# bench/results/studies/<study>/, and RUNS.txt there records the commit, whether the tree was
# clean, the exact sweep command and when it started and finished.
#
#   bash bench/apple_gold_studies.sh STUDY [STUDY...]
#
# Studies: exp_coef (PPO+EXP bonus coefficient {5,10,20,50}, seed 0), sil_m (PPO+SIL updates
# per PPO update {0.5,1,2}, seed 0; M=4 is the default and its three seeds are in
# bench/results/apple_gold), dtra (DTRA seeds 0-2), exp_seeds (PPO+EXP at EXP_COEF, seeds 1, 2;
# seed 0 is in exp_coef), exp5_seeds (the same at coefficient 5),
# all at STEPS; horizon_2m, horizon_3m, horizon_5m (DTSIL seeds 0-2 with that total_steps, the
# horizon of the exploitation schedule; 10M is bench/results/apple_gold); at STUDY_STEPS,
# seed 0: dt (Appendix E.1, Delta t in {2,4,6,8,10} with m = 10), delta (E.2, cell side
# {0.08,0.1,0.12,0.14} of the normalised location and 0 = one grid square), sticky (F, DTSIL
# and DTRA with sticky actions p in {0,0.1,0.2,0.3} on apple_gold_fixed: the paper's study is
# of the deterministic maze, where DTRA's replay succeeds at p = 0).
# Environment: STEPS (default 1e7), STUDY_STEPS (default 3e6), EXP_COEF (default 10).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=.venv/bin/python
STEPS=${STEPS:-1e7}
EXP_COEF=${EXP_COEF:-10}
STUDY_STEPS=${STUDY_STEPS:-3e6}

study_args() {
    case $1 in
        exp_coef) echo "--algos ppo_exp --seeds 0 --set exploration.coef=5,10,20,50" ;;
        sil_m) echo "--algos ppo_sil --seeds 0 --set sil.num_updates=0.5,1,2" ;;
        dtra) echo "--algos dtra --seeds 0-2" ;;
        exp_seeds) echo "--algos ppo_exp --seeds 1,2 --set exploration.coef=$EXP_COEF" ;;
        exp5_seeds) echo "--algos ppo_exp --seeds 1,2 --set exploration.coef=5" ;;
        horizon_2m) echo "--steps 2e6 --algos dtsil --seeds 0-2" ;;
        horizon_3m) echo "--steps 3e6 --algos dtsil --seeds 0-2" ;;
        horizon_5m) echo "--steps 5e6 --algos dtsil --seeds 0-2" ;;
        dt) echo "--steps $STUDY_STEPS --algos dtsil --seeds 0 --set imitation.lookahead=2,4,6,8,10" ;;
        delta) echo "--steps $STUDY_STEPS --algos dtsil --seeds 0 --set task.cell_size=0,0.08,0.1,0.12,0.14" ;;
        sticky) echo "--steps $STUDY_STEPS --tasks apple_gold_fixed --algos dtsil,dtra --seeds 0 --set task.sticky_prob=0,0.1,0.2,0.3" ;;
        *) echo "unknown study $1" >&2; return 2 ;;
    esac
}

for study in "$@"; do
    args=$(study_args "$study")
    steps=$STEPS
    case " $args " in *" --steps "*) steps=$(sed 's/.*--steps \([^ ]*\).*/\1/' <<< "$args")
        args=$(sed 's/--steps [^ ]* //' <<< "$args") ;; esac
    tasks=apple_gold  # a study naming its own --tasks replaces it
    case " $args " in *" --tasks "*) tasks=$(sed 's/.*--tasks \([^ ]*\).*/\1/' <<< "$args")
        args=$(sed 's/--tasks [^ ]* //' <<< "$args") ;; esac
    COMMON=(--tasks "$tasks" --steps "$steps" --num-cpus 2 --threshold 8.4
            --set torch_threads=1 --set tensorboard=false --set log_every=2)
    runs=runs/studies/$study
    out=bench/results/studies/$study
    mkdir -p "$runs" "$out"
    dirty=$(git status --porcelain --untracked-files=no | wc -l)
    # shellcheck disable=SC2086
    cmd="$PY -m hdtsil.cli.sweep ${COMMON[*]} $args --out $runs"
    {
        echo "commit $(git rev-parse HEAD) clean=$([ "$dirty" = 0 ] && echo true || echo false)"
        echo "command: $cmd"
        echo "started $(date -u +%FT%TZ) on $(nproc) cores"
    } > "$out/RUNS.txt"
    # shellcheck disable=SC2086
    $PY -m hdtsil.cli.sweep "${COMMON[@]}" $args --out "$runs" || echo "sweep exit $?" >> "$out/RUNS.txt"
    echo "finished $(date -u +%FT%TZ)" >> "$out/RUNS.txt"
    for d in "$runs"/*/; do
        [ -f "$d/metrics.csv" ] || continue
        name=$(basename "$d")
        mkdir -p "$out/$name"
        cp "$d/config.json" "$d/metrics.csv" "$out/$name/"
    done
    cp "$runs"/summary.* "$runs"/curves*.png "$out/" 2>/dev/null || true
done

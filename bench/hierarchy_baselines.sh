#!/usr/bin/env bash
# The like-for-like baselines of the hierarchy's zero-shot results (docs/hierarchy.md,
# bench/results/hierarchy/README.md): every one trained on train12 from the RGB map, with the
# hierarchy's periodic val6 evaluation (the same schedule, 60 episodes, 10 per structure), so
# that the curves compare at equal steps; each run chained with --resume (run it again to go
# on after an interruption).
#
#   bash bench/hierarchy_baselines.sh NAME SEED [STEPS]    # one run, in the foreground
#
# NAME:
#   flat_dtsil_rgb  flat DTSIL on the map image (CNN encoder); no long-term goal: it follows
#                   its buffer's demonstrations, none for an unseen structure
#   goal_ppo        a flat goal-conditioned PPO: the map and the gold's cell as a fourth plane
#                   (task option goal_plane): navigation with a given goal, one level
#   cnn_high        the hierarchy with the paper's CNN high level (hier.high_net=cnn) in place
#                   of the value propagation, own goal: what the propagation adds
#   ppo_exp         PPO+EXP on the map (CNN), lambda 5 (searched at 1M steps, README "Baselines")
#
# Runs go to $RUNS (default /work/runs/baselines), one torch thread each; STEPS defaults to 3e6.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
RUNS=${RUNS:-/work/runs/baselines}
NAME=$1
SEED=$2
STEPS=${3:-3e6}
CNN=(--set task.obs_type=rgb --set net.encoder=cnn --set net.cnn_dtype=float32)
case "$NAME" in
    flat_dtsil_rgb) ARGS=(--algo dtsil "${CNN[@]}") ;;
    goal_ppo) ARGS=(--algo ppo "${CNN[@]}" --set task.goal_plane=true) ;;
    cnn_high) ARGS=(--algo hdtsil --set hier.high_net=cnn) ;;
    ppo_exp) ARGS=(--algo ppo_exp "${CNN[@]}" --set exploration.coef=5) ;;
    *) echo "unknown baseline $NAME (flat_dtsil_rgb, goal_ppo, cnn_high, ppo_exp)" >&2; exit 2 ;;
esac
OUT="$RUNS/${NAME}_s$SEED"
mkdir -p "$RUNS"
RESUME=()
[ -f "$OUT/config.json" ] && RESUME=(--resume)
exec $PY -m hdtsil.train --tasks train12 --steps "$STEPS" --seed "$SEED" --out "$OUT" \
    --eval_every 500000 --set torch_threads=1 --no-progress --tensorboard false "${ARGS[@]}" \
    "${RESUME[@]}"

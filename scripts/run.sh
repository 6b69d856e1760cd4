#!/usr/bin/env bash
# Installs what gcq needs, builds it, and runs the main job: trains the GCQ world model on the
# built-in 2D maze (runs/maze), fits the move-validity head (which intended moves succeed), evaluates prediction out to 128
# steps on held-out episodes and unseen mazes, from effective and from intended actions (the
# first evaluation trains the FD-gcqnet feature network once, into the cache folder:
# $GCQ_CACHE, else $XDG_CACHE_HOME/gcq, else ~/.cache/gcq), writes prediction strips, reads
# actions back (inverse model) and plans to goals; each evaluation writes a self-contained
# report.html, and ends with the run's figure table (RUN/figures.json, the README's table).
# Idempotent: a finished run is evaluated again, an interrupted one resumes.
#
#   ./scripts/run.sh [--quick] [gcq train options, e.g. --train.steps 200]
#
# --quick runs the same job on tiny settings (a few training steps, a few episodes): the
# check that the whole job works, in about a minute and a half. Environment: GCQ_RUN (the run
# folder, default runs/maze; runs/maze-quick with --quick), GCQ_BUILD_DIR (default build),
# GCQ_SKIP_SETUP=1 (use the existing build in GCQ_BUILD_DIR: no apt, no rebuild).
set -euo pipefail
cd "$(dirname "$0")/.."

quick=0
if [ "${1:-}" = "--quick" ]; then
  quick=1
  shift
fi
build=${GCQ_BUILD_DIR:-build}
if [ "${GCQ_SKIP_SETUP:-0}" != 1 ]; then
  GCQ_BUILD_DIR=$build ./scripts/setup.sh
fi
gcq=$build/gcq
[ -x "$gcq" ] || { echo "run.sh: $gcq is missing (build first, or unset GCQ_SKIP_SETUP)" >&2; exit 1; }

if [ $quick = 1 ]; then
  run=${GCQ_RUN:-runs/maze-quick}
  train_opts=(--train.steps 20 --train.warmup 5 --train.checkpoint_every 10 --data.mazes 16 --data.episodes_per_maze 2)
  eval_opts=(--eval.episodes 8 --eval.horizon 32 --eval.fd_episodes 32)
  predict_opts=(--episodes 2)
  inverse_opts=(--episodes 4)
  plan_opts=(--pairs 4 --max-steps 40)
  validity_opts=(--epochs 5 --eval-episodes 8)
else
  run=${GCQ_RUN:-runs/maze}
  train_opts=()
  eval_opts=()
  predict_opts=()
  inverse_opts=()
  plan_opts=(--pairs 20)  # gcq plan --run runs/maze: the full 100 pairs
  validity_opts=()
fi

if [ -f "$run/checkpoint.pt" ]; then
  "$gcq" train --run "$run" --resume ${train_opts[@]+"${train_opts[@]}"} "$@"
else
  "$gcq" train --run "$run" ${train_opts[@]+"${train_opts[@]}"} "$@"
fi
"$gcq" validity --run "$run" ${validity_opts[@]+"${validity_opts[@]}"}
"$gcq" eval --run "$run" ${eval_opts[@]+"${eval_opts[@]}"}
"$gcq" predict --run "$run" ${predict_opts[@]+"${predict_opts[@]}"}
"$gcq" predict --run "$run" --unseen ${predict_opts[@]+"${predict_opts[@]}"}
"$gcq" predict --run "$run" --unseen --actions effective ${predict_opts[@]+"${predict_opts[@]}"}
"$gcq" inverse --run "$run" ${inverse_opts[@]+"${inverse_opts[@]}"}
"$gcq" plan --run "$run" ${plan_opts[@]+"${plan_opts[@]}"}
"$gcq" cann --out "$run/cann" >/dev/null
# The run's figures, as the README's table shows them (scripts/figures.py; standard-library Python).
python3 scripts/figures.py collect "$run" --variant "$run" --out "$run/figures.json"
python3 scripts/figures.py summary "$run/figures.json"
echo "reports: $run/eval/report.html $run/plan/report.html $run/inverse/report.html"
echo "pictures: $run/samples.png $run/eval/*.png $run/predict/*.png $run/inverse/*.png $run/plan/*.png $run/cann/*.png"

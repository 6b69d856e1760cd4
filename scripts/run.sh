#!/usr/bin/env bash
# Installs what gcq needs, builds it, and runs the main job: trains the GCQ world model on the
# built-in 2D maze (runs/maze), evaluates prediction out to 128 steps on held-out episodes and
# unseen mazes (the first evaluation trains the FD-gcqnet feature network once, into
# ~/.cache/gcq), writes prediction strips, reads actions back (inverse model) and plans to
# goals; each evaluation writes a self-contained report.html. Idempotent: a finished run is evaluated again, an interrupted one resumes. Extra arguments go to `gcq train` (e.g. --train.steps 200).
set -euo pipefail
cd "$(dirname "$0")/.."
./scripts/setup.sh
run=runs/maze
if [ -f "$run/checkpoint.pt" ]; then
  ./build/gcq train --run "$run" --resume "$@"
else
  ./build/gcq train --run "$run" "$@"
fi
./build/gcq eval --run "$run"
./build/gcq predict --run "$run"
./build/gcq predict --run "$run" --unseen
./build/gcq inverse --run "$run"
./build/gcq plan --run "$run" --pairs 20   # gcq plan --run runs/maze: the full 100 pairs
./build/gcq cann --out "$run/cann" >/dev/null
echo "reports: $run/eval/report.html $run/plan/report.html $run/inverse/report.html"
echo "pictures: $run/samples.png $run/eval/*.png $run/predict/*.png $run/inverse/*.png $run/plan/*.png $run/cann/*.png"

#!/usr/bin/env bash
# Installs what gcq needs, builds it, and runs the main job: trains the GCQ world model on the
# built-in 2D maze (runs/maze), evaluates prediction out to 128 steps on held-out episodes and
# unseen mazes, and writes prediction strips. Idempotent: a finished run is evaluated again,
# an interrupted one resumes. Extra arguments go to `gcq train` (e.g. --train.steps 200).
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
./build/gcq cann --out "$run/cann" >/dev/null
echo "pictures: $run/eval/*.png $run/predict/*.png $run/cann/*.png"

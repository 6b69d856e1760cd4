#!/usr/bin/env bash
# Steps per second of `gcq train` in one process and data-parallel over 2 ranks on this
# machine (localhost, Gloo), at the same whole batch: 1 rank x train.batch B against 2 ranks x
# B/2, each rank at --threads T/ranks so both use the same cores. The point on one small
# machine is the launch path and its overhead, not a speed-up. Times come from the runs'
# metrics (training seconds, start-up excluded).
#
#   bench/bench_data_parallel.sh [STEPS] [BATCH] [THREADS]   (defaults 30 16 2)
set -euo pipefail
cd "$(dirname "$0")/.."
steps=${1:-30} batch=${2:-16} threads=${3:-2}
gcq=${GCQ_BUILD_DIR:-build}/gcq
[ -x "$gcq" ] || { echo "bench_data_parallel: $gcq is missing (build first)" >&2; exit 1; }
dir=$(mktemp -d)
trap 'rm -rf "$dir"' EXIT
common=(--train.steps "$steps" --train.log_every 1 --train.checkpoint_every 100000)

rate() {  # steps per second between the first and the last logged step
  python3 - "$1/metrics.jsonl" <<'PY'
import json, sys
rows = [json.loads(l) for l in open(sys.argv[1]) if l.strip()]
a, b = rows[0], rows[-1]
print(f"{(b['step'] - a['step']) / (b['seconds'] - a['seconds']):.3f}")
PY
}

"$gcq" train --run "$dir/one" --threads "$threads" --train.batch "$batch" "${common[@]}" >"$dir/one.log" 2>&1
one=$(rate "$dir/one")

port=$((20000 + RANDOM % 20000))
half=$((batch / 2)) per=$(( threads / 2 > 0 ? threads / 2 : 1 ))
for r in 0 1; do
  RANK=$r WORLD_SIZE=2 LOCAL_RANK=$r MASTER_ADDR=127.0.0.1 MASTER_PORT=$port GLOO_SOCKET_IFNAME=lo \
    "$gcq" train --run "$dir/two" --threads "$per" --train.batch "$half" "${common[@]}" >"$dir/two.$r.log" 2>&1 &
done
wait
two=$(rate "$dir/two")
echo "gcq train, default model, whole batch $batch, $steps steps, $threads threads in all:"
echo "  1 rank  x batch $batch  (--threads $threads): $one steps/s"
echo "  2 ranks x batch $half   (--threads $per each): $two steps/s  ($(python3 -c "print(f'{$two/$one:.2f}')")x)"

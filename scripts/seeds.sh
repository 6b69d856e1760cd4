#!/usr/bin/env bash
# Trains and evaluates one configuration at N seeds (train.seed 0 .. N-1) and prints its
# figures with the mean and standard deviation over the seeds (scripts/figures.py table).
#
#   ./scripts/seeds.sh N NAME [gcq train options, e.g. --model.spatial heat --model.patch_shift 0]
#
# Each seed trains into RUNS/NAME/seed-S (RUNS: GCQ_RUNS, default runs; an interrupted run
# resumes, a finished one is only evaluated again), is evaluated by gcq eval with
# GCQ_EVAL_OPTS (default: --eval.episodes 64 --eval.fd false) and kept in
# RUNS/NAME/seed-S.json. Uses the build in GCQ_BUILD_DIR (default build; ./scripts/setup.sh
# makes it).
set -euo pipefail
cd "$(dirname "$0")/.."

if [ $# -lt 2 ] || ! [[ "$1" =~ ^[1-9][0-9]*$ ]]; then
  echo "seeds.sh: usage: ./scripts/seeds.sh N NAME [gcq train options] (N >= 1 seeds), got: $*" >&2
  exit 2
fi
n=$1 name=$2
shift 2
case "$*" in
  *--train.seed*|*--run*) echo "seeds.sh: the seeds and run folders are the script's: drop --train.seed and --run" >&2; exit 2 ;;
esac
gcq=${GCQ_BUILD_DIR:-build}/gcq
[ -x "$gcq" ] || { echo "seeds.sh: $gcq is missing (build with ./scripts/setup.sh)" >&2; exit 1; }
read -r -a eval_opts <<< "${GCQ_EVAL_OPTS:---eval.episodes 64 --eval.fd false}"

files=()
for ((s = 0; s < n; s++)); do
  run=${GCQ_RUNS:-runs}/$name/seed-$s
  resume=()
  [ -f "$run/checkpoint.pt" ] && resume=(--resume)
  "$gcq" train --run "$run" --train.seed "$s" ${resume[@]+"${resume[@]}"} "$@"
  "$gcq" eval --run "$run" "${eval_opts[@]}"
  python3 scripts/figures.py collect "$run" --variant "$name" --out "$run.json"
  files+=("$run.json")
done
python3 scripts/figures.py table "${files[@]}"

#!/usr/bin/env bash
# Installs what gcq needs, builds it, and runs the test suite (CTest). Idempotent.
# With --fuzz, also builds the fuzz targets (clang) and runs each for GCQ_FUZZ_SECONDS
# (default 5) seconds (scripts/fuzz.sh); off by default: the fuzz build alone takes longer
# than the suite may add (docs/reliability.md).
set -euo pipefail
cd "$(dirname "$0")/.."
fuzz=0
for arg in "$@"; do
  case "$arg" in
    --fuzz) fuzz=1 ;;
    *) echo "usage: scripts/test.sh [--fuzz]" >&2; exit 2 ;;
  esac
done
./scripts/setup.sh
export GCQ_THREADS="${GCQ_THREADS:-2}"
ctest --test-dir "${GCQ_BUILD_DIR:-build}" --output-on-failure --timeout 600 -j1
if [ "$fuzz" -eq 1 ]; then
  ./scripts/fuzz.sh "${GCQ_FUZZ_SECONDS:-5}"
fi

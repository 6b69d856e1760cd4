#!/usr/bin/env bash
# Installs what gcq needs, builds it, and runs the test suite (CTest). Idempotent.
set -euo pipefail
cd "$(dirname "$0")/.."
./scripts/setup.sh
export GCQ_THREADS="${GCQ_THREADS:-2}"
ctest --test-dir "${GCQ_BUILD_DIR:-build}" --output-on-failure --timeout 600 -j1

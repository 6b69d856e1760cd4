#!/usr/bin/env bash
# Installs what gcq needs, builds it, and runs the main job: the CANN demonstration, which
# simulates the attractor network and writes its pictures to out/cann. Idempotent.
set -euo pipefail
cd "$(dirname "$0")/.."
./scripts/setup.sh
./build/gcq cann --out out/cann "$@"

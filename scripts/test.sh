#!/usr/bin/env bash
# Installs what gcq needs, builds it, runs the test suite (CTest), then fuzzes every file loader
# briefly. Idempotent.
#
#   ./scripts/test.sh [--no-fuzz] [--sanitize]
#
# After the suite, scripts/fuzz.sh builds the libFuzzer targets (clang) and runs each for
# GCQ_FUZZ_SECONDS (default 5) seconds from its corpus; a crash, hang or leak fails the run
# (docs/reliability.md). --no-fuzz skips that.
# --sanitize builds gcq, its program and its tests with AddressSanitizer and
# UndefinedBehaviorSanitizer into build-asan/ (or $GCQ_BUILD_DIR) and runs the same suite; any
# sanitizer report, from a test or from a gcq program a test starts, fails the run
# (docs/sanitizers.md).
set -euo pipefail
cd "$(dirname "$0")/.."

fuzz=1 sanitize=0
for arg in "$@"; do
  case "$arg" in
    --no-fuzz) fuzz=0 ;;
    --fuzz) fuzz=1 ;;  # the default; kept for scripts that ask for it
    --sanitize) sanitize=1 ;;
    *) echo "test.sh: unknown argument '$arg' (expected --no-fuzz, --sanitize or nothing)" >&2; exit 2 ;;
  esac
done

export GCQ_THREADS="${GCQ_THREADS:-2}"
if [ "$sanitize" = 0 ]; then
  ./scripts/setup.sh
  ctest --test-dir "${GCQ_BUILD_DIR:-build}" --output-on-failure --timeout 600 -j1
  if [ "$fuzz" -eq 1 ]; then
    ./scripts/fuzz.sh "${GCQ_FUZZ_SECONDS:-5}"
  fi
  exit
fi

build=${GCQ_BUILD_DIR:-build-asan}
GCQ_BUILD_DIR=$build GCQ_SANITIZE=address,undefined ./scripts/setup.sh

# Reports go to files as well as failing the process that meets them, so a finding in a gcq
# program that a test expects to fail (bad options, missing files) is not mistaken for the
# expected failure.
logs=$(cd "$build" && pwd)/sanitizer-logs
rm -rf "$logs"
mkdir -p "$logs"
export ASAN_OPTIONS="halt_on_error=1:abort_on_error=0:detect_leaks=1:check_initialization_order=1:strict_init_order=1:detect_stack_use_after_return=1:log_path=$logs/asan"
export UBSAN_OPTIONS="halt_on_error=1:print_stacktrace=1:log_path=$logs/ubsan"
rc=0
ctest --test-dir "$build" --output-on-failure --timeout 2400 -j1 || rc=$?
if [ -n "$(ls -A "$logs")" ]; then
  echo "test.sh: sanitizer reports ($logs):" >&2
  for f in "$logs"/*; do
    echo "---- $f" >&2
    cat "$f" >&2
  done
  rc=1
fi
exit "$rc"

#!/usr/bin/env bash
# Fuzzes every file loader (fuzz/targets.h) with libFuzzer, SECONDS each (default 60), and
# prints one row per target: executions, seconds, coverage (libFuzzer's cov: edges and ft:
# features) and crashes. Builds build-fuzz first (clang; idempotent), over the normal
# build's libgcq.a (build/, scripts/setup.sh). The corpora grow in build-fuzz/out/corpus/,
# from seeds written by gcq's own writers and the kept inputs in tests/data/fuzz/. A crash,
# hang, abort, leak or out-of-memory keeps its input in build-fuzz/out/artifacts/<target>/
# and makes the exit status nonzero.
#   scripts/fuzz.sh [SECONDS]      GCQ_FUZZ_TARGETS="npy png" scripts/fuzz.sh 10: some targets
#   GCQ_FUZZ_BASE=path/libgcq.a scripts/fuzz.sh: over that archive, without building build/
set -euo pipefail
cd "$(dirname "$0")/.."
seconds=${1:-60}
build=${GCQ_BUILD_DIR:-build}
fuzz_build=${GCQ_FUZZ_BUILD_DIR:-build-fuzz}
out=$fuzz_build/out
targets=${GCQ_FUZZ_TARGETS:-npy npz png jpeg idx cifar shapes_h5 checkpoint episodes config}

# clang and its sanitizer and libFuzzer runtimes (Debian 12: clang 14).
missing=()
for p in clang libclang-rt-14-dev; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
if [ ${#missing[@]} -gt 0 ]; then
  sudo=()
  [ "$(id -u)" -ne 0 ] && sudo=(sudo)
  echo "fuzz: installing ${missing[*]}"
  "${sudo[@]}" apt-get update -qq
  "${sudo[@]}" env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "${missing[@]}"
fi

# The rest of gcq comes from the normal build's libgcq.a (fuzz/CMakeLists.txt), or from the
# archive GCQ_FUZZ_BASE names (used as it is).
base=${GCQ_FUZZ_BASE:-}
if [ -z "$base" ]; then
  if [ ! -f "$build/build.ninja" ]; then
    cmake -S . -B "$build" -G Ninja -DCMAKE_BUILD_TYPE=Release >/dev/null
  fi
  cmake --build "$build" --target gcq
  base=$PWD/$build/libgcq.a
fi
cmake -S . -B "$fuzz_build" -G Ninja -DCMAKE_BUILD_TYPE=Release -DCMAKE_CXX_COMPILER=clang++ -DGCQ_FUZZ=ON \
  -DGCQ_FUZZ_BASE="$base" >/dev/null
cmake --build "$fuzz_build"

mkdir -p "$out/logs"
rm -rf "$out/seeds"
"$fuzz_build/fuzz/fuzz_seeds" "$out/seeds"
export GCQ_THREADS=1
export ASAN_OPTIONS=${ASAN_OPTIONS:-detect_leaks=1}
export LSAN_OPTIONS=${LSAN_OPTIONS:-suppressions=$PWD/fuzz/lsan.supp}
export UBSAN_OPTIONS=${UBSAN_OPTIONS:-print_stacktrace=1:halt_on_error=1}

status=0
printf '%-11s %10s %8s %7s %7s %8s\n' target executions seconds cov ft crashes
for t in $targets; do
  mkdir -p "$out/corpus/$t" "$out/artifacts/$t"
  dirs=("$out/corpus/$t" "$out/seeds/$t")
  [ -d "tests/data/fuzz/$t" ] && dirs+=("tests/data/fuzz/$t")
  before=$(find "$out/artifacts/$t" -type f | wc -l)
  start=$(date +%s.%N)
  rc=0
  # Full unwinding for the targets whose libraries' leaks fuzz/lsan.supp names (slower).
  case "$t" in checkpoint|shapes_h5) unwind=fast_unwind_on_malloc=0 ;; *) unwind=fast_unwind_on_malloc=1 ;; esac
  ASAN_OPTIONS="$ASAN_OPTIONS:$unwind" "$fuzz_build/fuzz/fuzz_$t" -max_total_time="$seconds" -rss_limit_mb=2048 -timeout=10 -print_final_stats=1 \
    -artifact_prefix="$out/artifacts/$t/" "${dirs[@]}" >"$out/logs/$t.log" 2>&1 || rc=$?
  end=$(date +%s.%N)
  execs=$(awk '/stat::number_of_executed_units/ {print $2}' "$out/logs/$t.log" | tail -1)
  cov=$(grep -o 'cov: [0-9]*' "$out/logs/$t.log" | tail -1 | cut -d' ' -f2)
  ft=$(grep -o 'ft: [0-9]*' "$out/logs/$t.log" | tail -1 | cut -d' ' -f2)
  crashes=$(($(find "$out/artifacts/$t" -type f | wc -l) - before))
  if [ "$rc" -ne 0 ] && [ "$crashes" -eq 0 ]; then crashes=1; fi  # died without an artifact
  printf '%-11s %10s %8.0f %7s %7s %8s\n' "$t" "${execs:-?}" "$(awk "BEGIN {print $end - $start}")" "${cov:-?}" "${ft:-?}" "$crashes"
  if [ "$crashes" -gt 0 ]; then
    status=1
    echo "  $t: see $out/logs/$t.log; inputs in $out/artifacts/$t/" >&2
  fi
done
exit $status

#!/usr/bin/env bash
# gcq on a GPU: builds against the CUDA LibTorch inside a PyTorch installation, runs the GPU
# tests, then the training-step benchmark on the GPU and on the CPU, and prints the figures.
# Installs nothing, so it runs on a GPU machine without a package registry (docs/gpu.md).
#
#   ./scripts/gpu.sh [BUILD_DIR]          build, test, benchmark (default BUILD_DIR: build-cuda)
#   ./scripts/gpu.sh pack DIR             on a Debian machine with scripts/setup.sh's packages:
#                                         copy the development files gcq builds against into
#                                         DIR, for a GPU machine that lacks them (GCQ_DEPS=DIR)
#
# Needs python3 with a CUDA PyTorch, CMake, Ninja and a C++17 compiler; and the libraries of
# scripts/setup.sh (libpng, libjpeg, zlib, BLAS, HDF5, minizip, nlohmann-json, CLI11, Gloo,
# GoogleTest), from the system or from GCQ_DEPS=DIR (a `pack` folder, searched first).
# GCQ_GPU_STEPS (default 20) timed steps on the GPU; the CPU times 3. GCQ_REHEARSE=1 goes on
# without a GPU (the GPU tests skip, the benchmark times the CPU alone): the script checked on
# any machine with a PyTorch.
set -euo pipefail
cd "$(dirname "$0")/.."

if [ "${1:-}" = pack ]; then
  out=${2:?usage: scripts/gpu.sh pack DIR}
  mkdir -p "$out"
  pkgs=(libpng-dev libpng16-16 libjpeg62-turbo-dev libjpeg62-turbo zlib1g-dev libopenblas0-pthread libhdf5-dev
        libhdf5-103-1 libsz2 libaec0 libcurl3-gnutls libminizip-dev libminizip1 nlohmann-json3-dev libcli11-dev
        libgtest-dev libgloo-dev)
  copy() {  # a file, or a link: relative links as links, links through /etc/alternatives resolved
    local f=$1
    mkdir -p "$out$(dirname "$f")"
    if [ -L "$f" ] && [ "$(readlink "$f" | cut -c1)" = / ]; then cp -L "$f" "$out$f"; else cp -a "$f" "$out$f"; fi
  }
  for p in "${pkgs[@]}"; do
    dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || { echo "gpu.sh pack: $p is not installed (run scripts/setup.sh)" >&2; exit 1; }
    dpkg -L "$p" | while read -r f; do
      [ -f "$f" ] || [ -L "$f" ] || continue
      case "$f" in /usr/share/doc/*|/usr/share/man/*|/usr/share/lintian/*|/usr/bin/*) continue ;; esac
      case "$(basename "$f")" in libgtest*.a|libgmock*.a) ;; *.a|liblapack*|*fortran*|*_cpp*|*hl*.so*) continue ;; esac
      copy "$f"
    done
  done
  # Through Debian's alternatives: BLAS (OpenBLAS; the names FindBLAS and cblas.h take) and HDF5's .pc.
  for f in /usr/lib/x86_64-linux-gnu/libblas.so /usr/lib/x86_64-linux-gnu/libblas.so.3 /usr/include/x86_64-linux-gnu/cblas.h \
           /usr/lib/x86_64-linux-gnu/pkgconfig/hdf5.pc; do
    copy "$f"
  done
  echo "gpu.sh: the development files are in $out ($(du -sh "$out" | cut -f1)); on the GPU machine: GCQ_DEPS=$out scripts/gpu.sh"
  exit
fi

build=${1:-build-cuda}
start=$(date +%s)
py=${GCQ_PYTHON:-python3}
read -r torch_version cuda_ok torch_prefix < <("$py" -c 'import torch; print(torch.__version__, torch.cuda.is_available(), torch.utils.cmake_prefix_path)') \
  || { echo "gpu.sh: $py cannot import torch (install PyTorch with CUDA, or set GCQ_PYTHON)" >&2; exit 1; }
echo "gpu.sh: PyTorch $torch_version, CUDA available: $cuda_ok, LibTorch at $torch_prefix"
rehearse=0
if [ "$cuda_ok" != True ]; then
  [ "${GCQ_REHEARSE:-0}" = 1 ] || { echo "gpu.sh: PyTorch sees no GPU; nothing to do here (the CPU build is scripts/setup.sh; GCQ_REHEARSE=1 rehearses)" >&2; exit 1; }
  rehearse=1
  echo "gpu.sh: no GPU: rehearsing (GPU tests skipped, the CPU timed alone)"
fi
command -v nvidia-smi >/dev/null && nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader

prefix="$torch_prefix"
if [ -n "${GCQ_DEPS:-}" ]; then
  deps=$(cd "$GCQ_DEPS" && pwd)
  prefix="$deps/usr;$deps/usr/lib/x86_64-linux-gnu/cmake;$prefix"
  export PKG_CONFIG_SYSROOT_DIR="$deps" PKG_CONFIG_PATH="$deps/usr/lib/x86_64-linux-gnu/pkgconfig:$deps/usr/share/pkgconfig"
  export LD_LIBRARY_PATH="$deps/usr/lib/x86_64-linux-gnu:$deps/usr/lib/x86_64-linux-gnu/hdf5/serial${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}"
  export CPATH="$deps/usr/include:$deps/usr/include/hdf5/serial${CPATH:+:$CPATH}"
  export LIBRARY_PATH="$deps/usr/lib/x86_64-linux-gnu${LIBRARY_PATH:+:$LIBRARY_PATH}"
fi
# LibTorch's own libraries (libgomp among them) at run time.
export LD_LIBRARY_PATH="$torch_prefix/../../lib${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}"

echo "gpu.sh: configuring $build"
cmake -S . -B "$build" -G Ninja -DCMAKE_BUILD_TYPE=Release -DCMAKE_PREFIX_PATH="$prefix" \
  -DGCQ_PYTHON=OFF -DGCQ_PYTHON3="$(command -v "$py")" >"$build.configure.log" 2>&1 \
  || { echo "gpu.sh: configuring failed (a missing library? see GCQ_DEPS above); the end of $build.configure.log:" >&2; tail -20 "$build.configure.log" >&2; exit 1; }
echo "gpu.sh: building ($(nproc) jobs)"
cmake --build "$build" --target gcq_cli gcq_tests bench_train_step -- -j"$(nproc)" >"$build.build.log" 2>&1 \
  || { echo "gpu.sh: the build failed; its first errors:" >&2; grep -m 20 -E "error|Error" "$build.build.log" >&2; exit 1; }
echo "gpu.sh: built in $(( $(date +%s) - start )) s"

# The GPU tests (not skipped here: a GPU is visible) and the CPU tests of what they share.
rc=0
"$build/gcq_tests" --gtest_filter='Device.*:Models.*:TwoStage.*:Nets.*:Train.FusedAdam*:Checkpoint*' --gtest_brief=1 \
  >"$build.tests.log" 2>&1 || rc=$?
grep -E "^\[  (PASSED|FAILED|SKIPPED) +\]|^\[==========\]" "$build.tests.log" || true
[ "$rc" = 0 ] || { echo "gpu.sh: tests failed; the failures:" >&2; grep -B2 -A12 "Failure" "$build.tests.log" | head -80 >&2; }

# The default training step (ViT, 16 clips x 8 frames of 32 x 32) on the GPU and on the CPU.
case_dir="$build/bench_case"
"$build/bench_train_step" write "$case_dir" >/dev/null
cpu=$("$build/bench_train_step" time "$case_dir" --threads "$(nproc)" --steps 3 --warmup 1)
if [ "$rehearse" = 1 ]; then
  echo "cpu: $cpu"
  echo "gpu.sh: rehearsal done in $(( $(date +%s) - start )) s"
  exit "$rc"
fi
gpu=$("$build/bench_train_step" time "$case_dir" --device cuda --steps "${GCQ_GPU_STEPS:-20}" --warmup 3)
echo "gpu: $gpu"
echo "cpu: $cpu"
"$py" - "$gpu" "$cpu" <<'EOF'
import json, sys
g, c = json.loads(sys.argv[1]), json.loads(sys.argv[2])
clips = 16
print(f"gpu.sh: training step (ViT, {clips} clips x 8 frames): GPU {g['ms_median']:.1f} ms ({clips / g['ms_median'] * 1e3:.0f} clips/s), "
      f"CPU {c['ms_median']:.1f} ms at {c['threads']} threads ({clips / c['ms_median'] * 1e3:.1f} clips/s): "
      f"{c['ms_median'] / g['ms_median']:.1f}x; first losses {g['first_loss']:.6f} (GPU) {c['first_loss']:.6f} (CPU)")
EOF
echo "gpu.sh: done in $(( $(date +%s) - start )) s"
exit "$rc"

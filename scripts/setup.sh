#!/usr/bin/env bash
# Installs gcq's system packages on Debian 12 (apt, with sudo when not root) and builds gcq
# into build/ (or $GCQ_BUILD_DIR) with CMake and Ninja. Safe to run again: installs only what is missing and
# rebuilds only what changed.
set -euo pipefail
cd "$(dirname "$0")/.."

packages=(
  build-essential cmake ninja-build ccache pkg-config
  libtorch-dev libopenblas0-pthread          # LibTorch; OpenBLAS (reference BLAS is ~35x slower)
  libblas-dev                                # cblas_sgemm for the fused attention
  libdnnl-dev                                # oneDNN's sgemm for the linear layers
  libgtest-dev libgmock-dev libbenchmark-dev # tests and benchmarks
  libcli11-dev nlohmann-json3-dev            # command line, configs
  libpng-dev libjpeg-dev zlib1g-dev          # images
  libhdf5-dev libminizip-dev                 # the real 3DShapes file (HDF5), MPI3D's .npz archives
  libgloo-dev                                # data-parallel training: the headers of c10d's Gloo process group
  plasma-workspace-wallpapers                # the photo world's default photographs
  gnuplot-nox                                # plots
  chromium fonts-dejavu-core                 # the HTML report test renders in headless Chromium
  dataset-fashion-mnist                      # training data of the FD-gcqnet feature network
  python3-torch python3-numpy                # the Python reference (tests/test_pyref.py) and the Python module
  python3-dev pybind11-dev                   # the Python module gcq (python/)
)

missing=()
for p in "${packages[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
if [ ${#missing[@]} -gt 0 ]; then
  sudo=()
  [ "$(id -u)" -ne 0 ] && sudo=(sudo)
  echo "setup: installing ${missing[*]}"
  "${sudo[@]}" apt-get update -qq
  "${sudo[@]}" env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "${missing[@]}"
fi

# OpenBLAS must provide libblas.so.3; Debian's alternatives pick it once it is installed,
# but a machine that had chosen the reference BLAS by hand keeps that choice.
if command -v update-alternatives >/dev/null; then
  blas=$(update-alternatives --query libblas.so.3-x86_64-linux-gnu 2>/dev/null | awk '/^Value:/ {print $2}')
  case "$blas" in *openblas*|"") ;; *) echo "setup: warning: libblas.so.3 is $blas, not OpenBLAS; matrix products will be slow" ;; esac
fi

build=${GCQ_BUILD_DIR:-build}
# GCQ_SANITIZE (e.g. address,undefined; scripts/test.sh --sanitize sets it) builds with sanitizers.
cmake -S . -B "$build" -G Ninja -DCMAKE_BUILD_TYPE=Release ${GCQ_SANITIZE:+-DGCQ_SANITIZE=$GCQ_SANITIZE} >/dev/null
cmake --build "$build"

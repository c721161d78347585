#!/usr/bin/env bash
# Installs the Debian packages a fresh machine lacks, then configures and builds specstream.
# Idempotent: packages already present are not reinstalled; the build is incremental.
#   scripts/setup.sh [BUILD_DIR] [extra cmake args...]     (default BUILD_DIR: build)
set -euo pipefail
cd "$(dirname "$0")/.."
build_dir=${1:-build}
shift || true

packages=(build-essential cmake pkg-config libfftw3-dev libeigen3-dev libtbb-dev liblz4-dev
          libxxhash-dev libjemalloc-dev libboost-dev libgtest-dev libcli11-dev nlohmann-json3-dev
          libpng-dev time)
# Extra packages for the test suite (real scans in libcgal-demo's data, clang for fuzzing).
if [ "${SPECSTREAM_TEST_DEPS:-0}" = 1 ]; then
  packages+=(libcgal-demo clang libclang-rt-14-dev)
fi
missing=()
for p in "${packages[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
if [ ${#missing[@]} -gt 0 ]; then
  echo "setup: installing ${missing[*]}"
  SUDO=""
  [ "$(id -u)" -ne 0 ] && SUDO=sudo
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
fi

cmake -S . -B "$build_dir" -DCMAKE_BUILD_TYPE=Release "$@" >/dev/null
cmake --build "$build_dir" -j"$(nproc)"

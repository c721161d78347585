#!/usr/bin/env bash
# Sets up (packages, configure, build) and runs the whole test suite with CTest.
#   scripts/test.sh                 Release build in build/
#   scripts/test.sh --sanitize      ASan + UBSan build in build-asan/
set -euo pipefail
cd "$(dirname "$0")/.."
build_dir=build
cmake_args=()
if [ "${1:-}" = "--sanitize" ]; then
  build_dir=build-asan
  cmake_args+=(-DSPECSTREAM_SANITIZE=ON -DCMAKE_BUILD_TYPE=RelWithDebInfo)
fi
SPECSTREAM_TEST_DEPS=1 scripts/setup.sh "$build_dir" "${cmake_args[@]}"
export ASAN_OPTIONS=${ASAN_OPTIONS:-detect_leaks=1:abort_on_error=0}
export UBSAN_OPTIONS=${UBSAN_OPTIONS:-print_stacktrace=1:halt_on_error=1}
cd "$build_dir"
ctest --output-on-failure -j"$(nproc)" --timeout 900

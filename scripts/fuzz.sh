#!/usr/bin/env bash
# Builds every libFuzzer target (fuzz/CMakeLists.txt) with clang and runs each for a number of
# seconds, seeded from fuzz/corpus/<target>/ (the growing corpus is kept in the build
# directory, never in the source tree). Prints executions per target; exits non-zero if any
# target found a crash (the reproducer is left in <build>/fuzz-artifacts/<target>/).
#   scripts/fuzz.sh [seconds-per-target=30] [build-dir=build-fuzz]
set -euo pipefail
seconds=${1:-30}
root=$(cd "$(dirname "$0")/.." && pwd)
build=${2:-$root/build-fuzz}
jobs=${JOBS:-2}

CC=clang CXX=clang++ cmake -S "$root" -B "$build" -DSPECSTREAM_FUZZ=ON \
  -DSPECSTREAM_BUILD_TESTS=OFF -DCMAKE_BUILD_TYPE=RelWithDebInfo >/dev/null
targets=$(grep -ho 'specstream_add_fuzzer( *[a-z0-9_]*' "$root/fuzz/CMakeLists.txt" |
          sed 's/.*( *//' | grep -v '^name$' | sort -u)
make -C "$build" -j"$jobs" $targets >/dev/null

status=0
printf '%-16s %12s %10s %s\n' target execs exec/s result
for t in $targets; do
  corpus="$build/fuzz-corpus/$t"
  artifacts="$build/fuzz-artifacts/$t"
  mkdir -p "$corpus" "$artifacts"
  seeds=()
  [ -d "$root/fuzz/corpus/$t" ] && seeds=("$root/fuzz/corpus/$t")
  dict=()
  case $t in
    fuzz_ply) dict=(-dict="$root/fuzz/ply.dict") ;;
    fuzz_xyz|fuzz_off) dict=(-dict="$root/fuzz/text.dict") ;;
    *) [ -f "$root/fuzz/$t.dict" ] && dict=(-dict="$root/fuzz/$t.dict") ;;
  esac
  log="$build/fuzz-artifacts/$t.log"
  set +e
  "$build/fuzz/$t" "$corpus" "${seeds[@]}" "${dict[@]}" -max_total_time="$seconds" \
    -rss_limit_mb=2560 -malloc_limit_mb=512 -timeout=10 -print_final_stats=1 \
    -artifact_prefix="$artifacts/" >"$log" 2>&1
  rc=$?
  set -e
  execs=$(grep -o 'stat::number_of_executed_units: *[0-9]*' "$log" | grep -o '[0-9]*$' || echo 0)
  rate=$(grep -o 'stat::average_exec_per_sec: *[0-9]*' "$log" | grep -o '[0-9]*$' || echo 0)
  if [ $rc -eq 0 ]; then result=ok; else result="CRASH (rc $rc, see $log)"; status=1; fi
  printf '%-16s %12s %10s %s\n' "$t" "${execs:-0}" "${rate:-0}" "$result"
done
exit $status

#!/usr/bin/env bash
# Determinism at scale (reliability plan R11, issue 6): one generated input run through the whole
# pipeline with different thread counts and memory budgets; every output's sha256 must equal
# the first's (the soak in scripts/crash-soak.sh adds "with interruption"). Prints a table and
# writes docs/benchmarks/determinism.md (or $DOC). Exit 1 if any output differs.
#   scripts/determinism.sh [POINTS]            (default 50M)
# SPECSTREAM, BENCH_DIR (default /work/bench-engine), KEEP_INPUTS as in scripts/bench-engine.sh.
# CONFIGS overrides the runs: "threads:memory ..." (default "2:1GiB 1:1GiB 2:256MiB 2:2GiB").
set -euo pipefail
cd "$(dirname "$0")/.."
root=$PWD
if [ -n "${SPECSTREAM:-}" ]; then
  ss=$SPECSTREAM
else
  scripts/setup.sh build >/dev/null
  ss=$root/build/bin/specstream
fi
work=${BENCH_DIR:-/work/bench-engine}
size=${1:-50M}
doc=${DOC:-docs/benchmarks/determinism.md}
configs=(${CONFIGS:-2:1GiB 1:1GiB 2:256MiB 2:2GiB})
mkdir -p "$work"
in="$work/torus-$size.ply"
if [ ! -f "$in" ]; then
  echo "== generating $size points"
  "$ss" -q generate --shape bumpy-torus --points "$size" --noise 0.001 --seed 1 --out "$in"
fi
load=$(uptime | sed 's/.*load average: //')
rows=()
first=""
status=0
for cfg in "${configs[@]}"; do
  threads=${cfg%%:*}
  memory=${cfg#*:}
  out="$work/det-$size-$threads-$memory.ply"
  job="$work/det-$size-$threads-$memory.job"
  rm -rf "$out" "$job"
  echo "== run $size, --threads $threads --memory $memory"
  t0=$(date +%s.%N)
  "$ss" -q run "$in" "$out" --job "$job" --threads "$threads" --memory "$memory" \
    --report "$job.report.json"
  t1=$(date +%s.%N)
  sha=$(sha256sum "$out" | cut -d' ' -f1)
  peak=$(python3 -c "import json;print(json.load(open('$job.report.json'))['peak_private_memory_bytes']>>20)")
  [ -z "$first" ] && first=$sha
  same=yes
  [ "$sha" = "$first" ] || { same=NO; status=1; }
  secs=$(python3 -c "print(f'{$t1 - $t0:.1f}')")
  rows+=("| $threads | $memory | $secs s | $peak MiB | \`${sha:0:16}…\` | $same |")
  rm -rf "$out" "$job" "$job.report.json"
done
[ "${KEEP_INPUTS:-0}" = 1 ] || rm -f "$in"
{
  echo "# Determinism at scale (issue 6, R11)"
  echo
  echo "Measured $(date +%F) on $(nproc) cores, load average before: $load."
  echo "Input: \`specstream generate --shape bumpy-torus --points $size --noise 0.001 --seed 1\`;"
  echo "each row is \`specstream -q run IN OUT --job JOB --threads T --memory M\` on a fresh job"
  echo "directory. Reproduce with \`scripts/determinism.sh $size\`."
  echo
  echo "| threads | memory | wall | peak private | output sha256 | equal to the first |"
  echo "|---:|---|---:|---:|---|---|"
  printf '%s\n' "${rows[@]}"
} > "$doc"
cat "$doc"
exit $status

#!/usr/bin/env bash
# Import and export throughput and peak memory on a large generated binary PLY.
# Prints a table and writes docs/benchmarks/io.md.
#   scripts/bench-io.sh [POINTS]      (default 50M)
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh build >/dev/null
ss=$(pwd)/build/bin/specstream
n=${1:-50M}
work=${BENCH_DIR:-/tmp/specstream-bench}
mkdir -p "$work"
in="$work/terrain-$n.ply"
measure() {  # label, command...: prints "label seconds peak_kib"
  local label=$1; shift
  /usr/bin/time -f "%e %M" -o "$work/time.txt" "$@" >/dev/null 2>&1
  echo "$label $(tail -1 "$work/time.txt")"
}
[ -f "$in" ] || measure generate $ss -q generate --shape terrain --points "$n" --noise 0.001 --seed 1 --out "$in" > "$work/gen.txt"
count=$($ss info "$in" | awk '/^points|^count/ {gsub(",","",$2); print $2; exit}')
rm -rf "$work/store"
imp=$(measure import $ss -q import "$in" --store "$work/store" --force)
exp=$(measure export $ss -q export "$work/store" "$work/export.ply")
python3 - "$count" "$(stat -c %s "$in")" "$imp" "$exp" <<'PY'
import sys, datetime, os
count = int(sys.argv[1]); size = int(sys.argv[2])
rows = [a.split() for a in sys.argv[3:]]
lines = ["| step | points | seconds | M points/s | MB/s | peak memory |", "|---|---:|---:|---:|---:|---:|"]
for label, sec, kib in rows:
    sec = float(sec)
    lines.append(f"| {label} | {count:,} | {sec:.2f} | {count/sec/1e6:.1f} | {size/sec/1e6:.0f} | {int(kib)/1024:.0f} MiB |")
table = "\n".join(lines)
print(table)
doc = ["# Import / export benchmark", "",
       f"A generated terrain scan as binary little-endian PLY ({size/1e9:.2f} GB, double positions, "
       f"float normals), {os.cpu_count()} cores, measured {datetime.date.today()}; page cache warm. "
       "Reproduce: `scripts/bench-io.sh 50M`. Peak memory is the maximum resident set "
       "(`/usr/bin/time`).", "", table, ""]
open("docs/benchmarks/io.md", "w").write("\n".join(doc))
PY

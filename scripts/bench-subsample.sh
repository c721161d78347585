#!/usr/bin/env bash
# Fourier subsampling against voxel-grid and random subsampling at equal output count (10% and
# 5% of the input) on noisy generated scans of 1 M points (bumpy torus, terrain), measured
# against the true surface; and the paper's David experiment in spirit: a 4,128,614-point
# generated scan reduced at 98% of the signal power. Prints the tables and writes them to
# docs/benchmarks/subsampling.md.
#   scripts/bench-subsample.sh [POINTS] [DAVID_POINTS]     (default: 1000000 4128614)
# BUILD_DIR (default build) selects the build; BENCH_DIR (default /tmp/specstream-bench) the
# scratch directory. The baselines are `specstream subsample --method voxel|random`.
set -euo pipefail
cd "$(dirname "$0")/.."
build=${BUILD_DIR:-build}
if [ ! -x "$build/bin/specstream" ]; then
  cmake -S . -B "$build" -DCMAKE_BUILD_TYPE=Release >/dev/null
  cmake --build "$build" -j"$(nproc)" --target specstream_cli
fi
ss=$build/bin/specstream
work=${BENCH_DIR:-/tmp/specstream-bench}
mkdir -p "$work"
n=${1:-1000000}
david=${2:-4128614}
noise=0.002

runs=()
for shape in bumpy-torus terrain; do
  in="$work/$shape-$n-noise$noise.ply"
  [ -f "$in" ] || $ss -q generate --shape "$shape" --points "$n" --noise "$noise" --seed 1 --out "$in"
  for pct in 10 5; do
    tag="$shape-$n-$pct"
    $ss -q subsample "$in" "$work/$tag-spectral.ply" --target-points "$pct%" \
      --report "$work/$tag-spectral.json"
    count=$(python3 -c "import json; print(json.load(open('$work/$tag-spectral.json'))['points_out'])")
    for m in voxel random; do
      $ss -q subsample "$in" "$work/$tag-$m.ply" --method "$m" --target-points "$count" \
        --report "$work/$tag-$m.json"
    done
    for m in spectral voxel random; do
      $ss -q compare "$work/$tag-$m.ply" --truth "$in" --json > "$work/$tag-$m-truth.json"
    done
    runs+=("$shape $pct $work/$tag")
  done
done

# The David experiment in spirit: a clean scan of the paper's size at 98% power (on a noisy
# scan, 98% of the power would be mostly noise; see docs/subsampling.md).
din="$work/bumpy-torus-$david-clean.ply"
[ -f "$din" ] || $ss -q generate --shape bumpy-torus --points "$david" --seed 2 --out "$din"
/usr/bin/time -f "%e %M" -o "$work/david.time" \
  $ss -q subsample "$din" "$work/david-out.ply" --keep-power 98% --report "$work/david.json"
$ss -q compare "$work/david-out.ply" --truth "$din" --json > "$work/david-truth.json"
$ss -q compare "$din" --truth "$din" --json > "$work/david-input-truth.json"

python3 - "$n" "$david" "$work" "${runs[@]}" <<'PY'
import json, sys, os, platform, datetime
n, david, work = int(sys.argv[1]), int(sys.argv[2]), sys.argv[3]
runs = [r.split() for r in sys.argv[4:]]
load = lambda p: json.load(open(p))
out = ["| surface | output | method | points | RMS to truth | max to truth | RMS / diagonal |",
       "|---|---|---|---:|---:|---:|---:|"]
for shape, pct, base in runs:
    for m in ("spectral", "voxel", "random"):
        rep, tr = load(f"{base}-{m}.json"), load(f"{base}-{m}-truth.json")["truth"]["distance"]
        name = f"**{m}**" if m == "spectral" else m
        out.append(f"| {shape} | {pct}% | {name} | {rep['points_out']:,} | {tr['rms']:.5f} | "
                   f"{tr['max']:.5f} | {100*tr['rms_rel']:.4f}% |")
quality = "\n".join(out)
s = load(f"{work}/david.json")
dt = load(f"{work}/david-truth.json")["truth"]["distance"]
di = load(f"{work}/david-input-truth.json")["truth"]["distance"]
secs, kb = open(f"{work}/david.time").read().split()
david_rows = [
    "| | this run | paper (David) |", "|---|---:|---:|",
    f"| input points | {s['points_in']:,} | 4,128,614 |",
    f"| output points | {s['points_out']:,} | 287,165 |",
    f"| reduction | {s['points_in']/s['points_out']:.1f} x | 14.4 x |",
    f"| signal power kept | {100*s['signal_power_kept']:.2f}% | ~98% |",
    f"| patches | {s['patches']:,} | 2,966 |",
    f"| Parseval estimate (max / RMS over patches) | {s['estimated_error']['max']:.2e} / {s['estimated_error']['rms']:.2e} | |",
    f"| measured: input points to output surface, RMS / max | {s['measured_error']['rms']:.2e} / {s['measured_error']['max']:.2e} | |",
    f"| output to the true surface, RMS / max | {dt['rms']:.2e} / {dt['max']:.2e} | |",
    f"| input to the true surface, RMS (generator accuracy) | {di['rms']:.2e} | |",
    f"| wall time (whole command) / peak RSS | {float(secs):.1f} s / {int(kb)/1024:.0f} MiB | 147 s (10%) |",
]
david_table = "\n".join(david_rows)
print(quality); print(); print(david_table)
doc = ["# Subsampling benchmark", "",
       f"Generated scans, {os.cpu_count()} cores, {platform.machine()}, measured {datetime.date.today()}. "
       "Reproduce: `scripts/bench-subsample.sh` (sizes as arguments).", "",
       f"## Quality at equal output count ({n:,} input points, noise 0.2% of the diagonal)", "",
       "`spectral` is `specstream subsample --target-points P%` (the error bound searched for the "
       "count); `voxel` (centroid of each occupied voxel, side bisected for the same count) and "
       "`random` (uniform without replacement) are `--method voxel|random --target-points N` "
       "with N the spectral output count. Distances are from each output point to the true "
       "surface (`specstream compare --truth`), model units.", "", quality, "",
       "The spectral output lies on the band-limited surface, so the noise is filtered away "
       "with the detail the sampling rate cannot carry; random subsampling keeps the input's "
       "noise, and voxel centroids average it only partly (voxels that straddle the noise band "
       "average one side of it).", "",
       f"## The David experiment in spirit ({david:,} points, 98% of the signal power)", "",
       "A clean generated bumpy torus, `specstream subsample --keep-power 98%`.",
       "", david_table, ""]
open("docs/benchmarks/subsampling.md", "w").write("\n".join(doc))
PY

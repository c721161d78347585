#!/usr/bin/env bash
# Per-stage times of the spectral pipeline in the form of the paper's Table 1, for generated
# scans of the paper's model sizes (460,800 and 4,128,614 points), with points/s and peak
# memory. Prints the table and writes it to docs/benchmarks/pipeline.md.
#   scripts/bench-pipeline.sh [SIZES...]     (default: 460800 4128614)
# SPECSTREAM=path/to/specstream uses that binary instead of building build/ first. The load
# average before each run is recorded: on a shared machine the times scale with it.
set -euo pipefail
cd "$(dirname "$0")/.."
if [ -n "${SPECSTREAM:-}" ]; then
  ss=$SPECSTREAM
else
  scripts/setup.sh build >/dev/null
  ss=build/bin/specstream
fi
work=${BENCH_DIR:-/tmp/specstream-bench}
mkdir -p "$work"
sizes=("$@")
[ ${#sizes[@]} -eq 0 ] && sizes=(460800 4128614)
reports=()
for n in "${sizes[@]}"; do
  in="$work/bumpy-torus-$n.ply"
  [ -f "$in" ] || $ss -q generate --shape bumpy-torus --points "$n" --noise 0.001 --seed 1 --out "$in"
  cut -d' ' -f1 /proc/loadavg > "$work/load-$n.txt"
  $ss -q filter "$in" "$work/out-$n.ply" --filter gaussian --report "$work/report-$n.json"
  reports+=("$work/report-$n.json")
done
python3 - "${reports[@]}" <<'PY'
import json, sys, platform, os, datetime
rows = [("Clustering", "clustering"), ("Patch merging", "patch_merging"), ("SDA", "sda"),
        ("DFT", "dft"), ("Blending functions", "blending_functions"),
        ("Total preprocess", "total_preprocess"), ("Spectral analysis", "spectral_analysis"),
        ("Inverse DFT", "inverse_dft"), ("Reconstruction", "reconstruction")]
reps = [json.load(open(p)) for p in sys.argv[1:]]
loads = [open(p.replace("report-", "load-").replace(".json", ".txt")).read().strip()
         for p in sys.argv[1:]]
out = []
out.append("| stage (seconds) | " + " | ".join(f"{r['points_in']:,} points" for r in reps) + " |")
out.append("|---|" + "---:|" * len(reps))
out.append("| patches | " + " | ".join(f"{r['patches']:,}" for r in reps) + " |")
for name, key in rows:
    out.append(f"| {name} | " + " | ".join(f"{r['seconds'][key]:.2f}" for r in reps) + " |")
def pipeline(r):
    s = r["seconds"]
    return s["total_preprocess"] + s["spectral_analysis"] + s["inverse_dft"] + s["reconstruction"]
out.append("| **Total (pipeline)** | " + " | ".join(f"**{pipeline(r):.2f}**" for r in reps) + " |")
out.append("| read + write | " + " | ".join(f"{r['seconds']['read'] + r['seconds']['write']:.2f}" for r in reps) + " |")
out.append("| whole command | " + " | ".join(f"{r['seconds']['total']:.2f}" for r in reps) + " |")
out.append("| points/s (pipeline) | " + " | ".join(f"{r['points_in']/pipeline(r)/1e6:.2f} M" for r in reps) + " |")
out.append("| peak memory | " + " | ".join(f"{r['peak_memory_bytes']/2**20:.0f} MiB" for r in reps) + " |")
out.append("| SDA RMS / diagonal | " + " | ".join(f"{100*r['sda_rms_relative_to_diagonal']:.4f}%" for r in reps) + " |")
out.append("| load average before the run | " + " | ".join(loads) + " |")
table = "\n".join(out)
print(table)
doc = ["# Pipeline benchmark (the paper's Table 1)", "",
       f"Generated noisy bumpy tori (noise 0.1% of the diagonal), filter `gaussian`, "
       f"{os.cpu_count()} cores, {platform.machine()}, measured {datetime.date.today()}.",
       "Reproduce: `scripts/bench-pipeline.sh`. The paper's figures (1.1 GHz Athlon) for its "
       "460,800 and 4,128,614 point models: 15.8 s and 189.6 s in all.", "", table, ""]
open("docs/benchmarks/pipeline.md", "w").write("\n".join(doc))
PY

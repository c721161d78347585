#!/usr/bin/env bash
# Peer benchmark, first table: specstream smoothing and subsampling against CGAL's point-set
# smoothing (jet, bilateral) and simplification (grid, hierarchy) on noisy generated scans
# (bumpy torus, terrain), measured against the true surface. Prints one table per task and
# writes them to docs/benchmarks/peers.md.
#   scripts/bench-peers.sh [POINTS]        (default: 1000000)
# BUILD_DIR (default build) selects the specstream build; PEER_BUILD_DIR (default
# /tmp/build-peers) the build of bench/peers (a separate CMake project, not part of the default
# build or CI); BENCH_DIR (default /tmp/specstream-peers) the scratch directory.
set -euo pipefail
cd "$(dirname "$0")/.."
root=$PWD
build=${BUILD_DIR:-build}
peer_build=${PEER_BUILD_DIR:-/tmp/build-peers}
work=${BENCH_DIR:-/tmp/specstream-peers}
n=${1:-1000000}
noise=0.002
k=24

# Peer library: Debian's header-only CGAL (with Eigen for the jet fits, TBB for the parallel
# tag). PCL and Open3D are the next peers; not installed in this pass.
missing=()
for pkg in libcgal-dev libeigen3-dev libtbb-dev; do
  dpkg -s "$pkg" >/dev/null 2>&1 || missing+=("$pkg")
done
if [ ${#missing[@]} -gt 0 ]; then
  sudo_cmd=""; [ "$(id -u)" -ne 0 ] && sudo_cmd=sudo
  $sudo_cmd apt-get install -y "${missing[@]}"
fi

if [ ! -x "$build/bin/specstream" ]; then
  cmake -S . -B "$build" -DCMAKE_BUILD_TYPE=Release >/dev/null
  cmake --build "$build" -j"$(nproc)" --target specstream_cli
fi
cmake -S bench/peers -B "$peer_build" -DCMAKE_BUILD_TYPE=Release >/dev/null
cmake --build "$peer_build" -j"$(nproc)" --target cgal_peer >/dev/null
ss=$root/$build/bin/specstream
peer=$peer_build/cgal_peer
mkdir -p "$work"

# timed TAG CMD...: wall seconds and peak RSS (KiB) of the whole process into TAG.time, its
# stdout into TAG.out.
timed() {
  local tag=$1; shift
  /usr/bin/time -f "%e %M" -o "$work/$tag.time" "$@" > "$work/$tag.out"
}

runs=()
for shape in bumpy-torus terrain; do
  runs+=("$shape")
  # PEERS_REPORT_ONLY=1 rewrites the tables from the results already in BENCH_DIR.
  [ -n "${PEERS_REPORT_ONLY:-}" ] && continue
  in="$work/$shape-$n-noise$noise.ply"
  [ -f "$in" ] || $ss -q generate --shape "$shape" --points "$n" --noise "$noise" --seed 1 --out "$in"
  $ss -q compare "$in" --truth "$in" --json > "$work/$shape-input-truth.json"
  # Smoothing.
  timed "$shape-ss-gaussian" $ss -q filter "$in" "$work/$shape-ss-gaussian.ply" --filter gaussian \
    --report "$work/$shape-ss-gaussian.json"
  timed "$shape-cgal-jet" $peer jet_smooth "$in" "$work/$shape-cgal-jet.ply" --k $k
  timed "$shape-cgal-bilateral" $peer bilateral "$in" "$work/$shape-cgal-bilateral.ply" --k $k \
    --sharpness 25 --iterations 3
  # Subsampling to 10%, the peers at the count specstream produced.
  timed "$shape-ss-sub" $ss -q subsample "$in" "$work/$shape-ss-sub.ply" --target-points 10% \
    --no-measure --report "$work/$shape-ss-sub.json"
  count=$(python3 -c "import json; print(json.load(open('$work/$shape-ss-sub.json'))['points_out'])")
  timed "$shape-cgal-grid" $peer grid "$in" "$work/$shape-cgal-grid.ply" --target "$count"
  timed "$shape-cgal-hierarchy" $peer hierarchy "$in" "$work/$shape-cgal-hierarchy.ply" \
    --target "$count"
  for m in ss-gaussian cgal-jet cgal-bilateral ss-sub cgal-grid cgal-hierarchy; do
    $ss -q compare "$work/$shape-$m.ply" --truth "$in" --json > "$work/$shape-$m-truth.json"
  done
done

python3 - "$n" "$work" "$k" "${runs[@]}" <<'PY'
import json, sys, platform, datetime, os, subprocess
n, work, k = int(sys.argv[1]), sys.argv[2], sys.argv[3]
shapes = sys.argv[4:]
load = lambda p: json.load(open(p))
DOC = """# Peer benchmark: specstream vs CGAL (smoothing, subsampling)

First table of the peer comparison: specstream's spectral smoothing and subsampling set beside
the point-set smoothing (jet fitting, bilateral) and simplification (grid, hierarchy) of CGAL on
the same noisy generated scans, measured against the true surface. PCL and Open3D are the next
peers; they are not installed in this pass.

Machine and run: {machine}. Inputs: {n} points per surface.

Reproduce (installs libcgal-dev, libeigen3-dev, libtbb-dev if missing, builds the driver
`bench/peers/cgal_peer` as a separate CMake project in /tmp/build-peers — it is not part of the
default build or CI — generates the inputs, runs everything and rewrites this file):

    scripts/bench-peers.sh            # 1,000,000 points; an argument sets another size

The commands it runs, per surface (`IN` = the generated input, `N` = specstream's output count):

    specstream generate --shape bumpy-torus|terrain --points 1000000 --noise 0.002 --seed 1 --out IN
    specstream filter IN OUT --filter gaussian                  # default wavelength 4s (sigma 0.75s)
    cgal_peer jet_smooth IN OUT --k 24                          # + jet_estimate_normals, k = 24
    cgal_peer bilateral IN OUT --k 24 --sharpness 25 --iterations 3
    specstream subsample IN OUT --target-points 10% --no-measure
    cgal_peer grid IN OUT --target N                            # cell size bisected to N +-1%
    cgal_peer hierarchy IN OUT --target N                       # cluster size bisected to N +-1%
    specstream compare OUT --truth IN --json                    # distances and normal angles
    /usr/bin/time -f "%e %M" ...                                # wall seconds, peak RSS

## Parameters

- specstream: documented defaults throughout (patches of 25-100 points per leaf, at most 4000
  per patch, 10% overlap, kappa 1; `gaussian` has its gain 1/2 at a wavelength of 4 mean
  spacings; `--target-points 10%` searches the error bound for 10% +-1% of the input).
  Threads: both cores.
- CGAL 5.5 (Debian, header only), Epick kernel, `Parallel_if_available_tag` with oneTBB.
  `jet_smooth_point_set(k = 24)` moves points but leaves their normals alone, so the driver
  re-estimates normals with `jet_estimate_normals(k = 24)`, oriented like the input's; both are
  in the algorithm time. `bilateral_smooth_point_set(k = 24, sharpness_angle = 25)` run 3 times
  (it updates the normals itself). `grid_simplify_point_set(cell)` and
  `hierarchy_simplify_point_set(size, maximum_variation = 1/3)` with the cell or cluster size
  bisected for specstream's output count:
{params}

## Smoothing

{smooth}

## Subsampling to 10%

{sub}

How to read the tables: *wall s* is the whole process (reading and writing the PLY included;
for grid and hierarchy also the parameter search); *algorithm s* is the algorithm alone (for
specstream the run report's total minus read and write, which for `subsample --target-points`
includes its own count search; for CGAL the driver's timer around the call); *time
specstream:peer* is the ratio of the algorithm times (below 1: specstream faster). Distances
are from every output point to the exact surface, model units, with the RMS also relative to
the bounding-box diagonal. Normal error is the angle to the exact normal at the nearest surface
point. Grid and hierarchy simplification pick a subset of the input points with the input's
normals, and the generator writes exact normals, so their normal error is not comparable
(shown as *input normals kept*); their points keep the input's full noise.

Caveats of this first pass:

- `bilateral_smooth_point_set` starts from the input normals, and the generator writes the
  *exact* normals, so bilateral smoothing is handed perfect normals it would not have on a real
  scan; its normal error (and part of its distance error) reflects that. specstream and the
  jet pass estimate normals from the noisy positions only. A fairer next run gives every method
  normals estimated from the noisy points (`specstream normals`) as input.
- At 1 M points and noise of 0.2% of the diagonal the noise sigma (~0.008 on the torus) is
  about two point spacings, so a 24-neighbourhood sees mostly noise: the jet fit with k = 24
  under-smooths,
  and the normal errors of every estimator that looks at a small neighbourhood are large.
  Neither k nor specstream's filter width was tuned to the noise here; both use defaults.
- `hierarchy_simplify_point_set` takes an integer cluster size, so the bisection cannot always
  hit the count within 1% (the bisection ended at size 14 for both surfaces); its row holds a
  few percent more points than specstream's.
- Grid and hierarchy keep input points, so they do not denoise; specstream's subsampling
  resamples the band-limited surface, which is why its distances are smaller at equal count.
- The machine's 2 cores were shared with other jobs during the run; times are indicative.

## Where specstream falls short

Generated from the numbers above: every peer that beats specstream on a column.

{short}
"""

def row(shape, tag, label, ss_alg, subset=False):
    wall, kib = open(f"{work}/{shape}-{tag}.time").read().split()[:2]
    wall = float(wall)
    t = load(f"{work}/{shape}-{tag}-truth.json")["truth"]
    d, a = t["distance"], t["normal_angle_deg"]
    out = open(f"{work}/{shape}-{tag}.out").read().split()
    if tag.startswith("ss-"):
        sec = load(f"{work}/{shape}-{tag}.json")["seconds"]
        alg = sec["total"] - sec.get("read", 0) - sec.get("write", 0)
    else:
        kv = dict(zip(out[::2], out[1::2]))
        alg = float(kv["seconds"]) + float(kv.get("normal_seconds", 0))
    normal = (f"{a['rms']:.2f}° / {a['max']:.1f}°" if not subset
              else "(input normals kept)")
    ratio = f"{ss_alg / alg:.2f}" if not tag.startswith("ss-") else "1"
    row.last = alg
    return (f"| {shape} | {label} | {d['count']:,} | {wall:.1f} | {alg:.2f} | {int(kib)/1024:.0f} | "
            f"{d['rms']:.3g} ({d['rms_rel']*100:.3f}%) | {d['max']:.3g} | {normal} | {ratio} |")

head = ("| surface | method | points | wall s | algorithm s | peak MiB | RMS to truth (of diagonal) "
        "| max to truth | normal error RMS / max | time specstream:peer |\n"
        "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|")
smooth, sub = [head], [head]
for s in shapes:
    inp = load(f"{work}/{s}-input-truth.json")["truth"]["distance"]
    smooth.append(f"| {s} | *noisy input* | {inp['count']:,} | | | | {inp['rms']:.3g} "
                  f"({inp['rms_rel']*100:.3f}%) | {inp['max']:.3g} | (exact normals) | |")
    smooth.append(row(s, "ss-gaussian", "specstream filter gaussian", 0)); w = row.last
    smooth.append(row(s, "cgal-jet", f"CGAL jet_smooth k={k} + jet normals", w))
    smooth.append(row(s, "cgal-bilateral", f"CGAL bilateral k={k}, 25°, 3 it.", w))
    sub.append(row(s, "ss-sub", "specstream subsample 10%", 0)); w = row.last
    sub.append(row(s, "cgal-grid", "CGAL grid_simplify (bisected cell)", w, subset=True))
    sub.append(row(s, "cgal-hierarchy", "CGAL hierarchy_simplify (bisected size)", w, subset=True))
params = {}
for s in shapes:
    for m in ("grid", "hierarchy"):
        kv = open(f"{work}/{s}-cgal-{m}.out").read().split()
        params[(s, m)] = (kv[1], kv[3], kv[5])
cpu = "unknown"
for line in open("/proc/cpuinfo"):
    if line.startswith("model name"):
        cpu = line.split(":", 1)[1].strip(); break
try:
    cgal = subprocess.run(["dpkg-query", "-W", "-f=${Version}", "libcgal-dev"],
                          capture_output=True, text=True).stdout
except Exception:
    cgal = "?"
machine = (f"{datetime.date.today()}, {cpu}, {os.cpu_count()} cores (shared), "
           f"{platform.system()} {platform.release()}, CGAL (Debian libcgal-dev) {cgal}")
tables = {"smooth": "\n".join(smooth), "sub": "\n".join(sub),
          "params": "\n".join(f"- {s} {m}: parameter {p} after {pr} probes ({t} s of search: in the "
                              f"wall time, not in the algorithm time)" for (s, m), (p, pr, t) in params.items()),
          "machine": machine, "n": f"{n:,}"}
json.dump(tables, open(f"{work}/tables.json", "w"))

# Where specstream falls short: every peer row that beats it on time, memory, RMS or max.
short = []
def parse(tag, s):
    wall, kib = open(f"{work}/{s}-{tag}.time").read().split()[:2]
    t = load(f"{work}/{s}-{tag}-truth.json")["truth"]
    return {"wall": float(wall), "mem": int(kib) / 1024, "rms": t["distance"]["rms"],
            "max": t["distance"]["max"], "nrms": t["normal_angle_deg"]["rms"]}
for s in shapes:
    for ss_tag, peers in (("ss-gaussian", ("cgal-jet", "cgal-bilateral")),
                          ("ss-sub", ("cgal-grid", "cgal-hierarchy"))):
        a = parse(ss_tag, s)
        for p in peers:
            b = parse(p, s)
            worse = []
            if b["wall"] < a["wall"]: worse.append(f"wall time {a['wall']:.1f} s vs {b['wall']:.1f} s")
            if b["mem"] < a["mem"]: worse.append(f"peak memory {a['mem']:.0f} vs {b['mem']:.0f} MiB")
            if b["rms"] < a["rms"]: worse.append(f"RMS {a['rms']:.3g} vs {b['rms']:.3g}")
            if b["max"] < a["max"]: worse.append(f"max {a['max']:.3g} vs {b['max']:.3g}")
            if ss_tag == "ss-gaussian" and b["nrms"] < a["nrms"]:
                worse.append(f"normal RMS {a['nrms']:.2f}° vs {b['nrms']:.2f}°")
            if worse:
                short.append(f"- {s}, against CGAL {p[5:]}: specstream is behind on " +
                             "; ".join(worse) + ".")
tables["short"] = "\n".join(short) if short else "- nowhere in this run."

doc = DOC.format(**tables)
open("docs/benchmarks/peers.md", "w").write(doc)
print("## Smoothing\n" + tables["smooth"] + "\n\n## Subsampling to 10%\n" + tables["sub"])
print("\n" + tables["params"] + "\n\n" + machine)
PY

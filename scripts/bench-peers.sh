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
  runs+=("$shape")
done

python3 - "$n" "$work" "$k" "${runs[@]}" <<'PY'
import json, sys, platform, datetime, os, subprocess
n, work, k = int(sys.argv[1]), sys.argv[2], sys.argv[3]
shapes = sys.argv[4:]
load = lambda p: json.load(open(p))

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
print("## Smoothing\n" + tables["smooth"] + "\n\n## Subsampling to 10%\n" + tables["sub"])
print("\n" + tables["params"] + "\n\n" + machine)
PY

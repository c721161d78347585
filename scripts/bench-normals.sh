#!/usr/bin/env bash
# Figures for out-of-core normal estimation; prints the tables and writes
# docs/benchmarks/normals.md.
#   scripts/bench-normals.sh [BUILD_DIR] [--large]
# BUILD_DIR (default build) must hold bin/specstream and tests/normals/bench_normals_ooc
# (make specstream_cli bench_normals_ooc). --large adds the 50 M point scan (~6 GB of disk in
# $TMPDIR, several minutes).
#   1. angular error vs the exact normals at noise sigma = 0.1% of the diagonal, for several k,
#      and the orientation (propagated, blocks of 4096 points so there are many blocks);
#   2. the Debian libcgal-demo point sets that ship with normals;
#   3. throughput and peak memory of `specstream normals STORE OUT.store` on generated scans
#      without normals (5 M, and 50 M with --large).
set -euo pipefail
here="$(cd "$(dirname "$0")/.." && pwd)"
build="$here/build"
large=0
for a in "$@"; do
  case "$a" in
    --large) large=1 ;;
    *) build="$(cd "$a" && pwd)" ;;
  esac
done
cli="$build/bin/specstream"
bench="$build/tests/normals/bench_normals_ooc"
for f in "$cli" "$bench"; do
  [[ -x "$f" ]] || { echo "missing $f (make specstream_cli bench_normals_ooc)" >&2; exit 2; }
done
work="$(mktemp -d "${TMPDIR:-/tmp}/bench-normals.XXXXXX")"
trap 'rm -rf "$work"' EXIT
out="$here/docs/benchmarks/normals.md"
mkdir -p "$(dirname "$out")"
nproc_="$(nproc)"

# 1. accuracy vs k
acc="$work/accuracy.txt"
: >"$acc"
for n in 50000 200000; do
  for shape in sphere torus bumpy-torus terrain; do
    for k in 16 24 32 48 64; do
      "$bench" accuracy "$shape" "$n" 0.001 "$k" 4096 | tee -a "$acc"
    done
  done
done

# 2. reference point sets
ref="$work/reference.txt"
: >"$ref"
cgal=/usr/share/doc/libcgal-dev/data.tar.gz
if [[ -f "$cgal" ]]; then
  sets="kitten.xyz hippo1.ply building.ply sphere_20k_normal.xyz"
  (cd "$work" && tar -xzf "$cgal" $(for s in $sets; do echo "data/points_3/$s"; done))
  for k in 16 48; do
    for s in $sets; do
      echo "$k $("$bench" reference "$work/data/points_3/$s" "$k")" | tee -a "$ref"
    done
  done
fi

# 3. throughput
thr="$work/throughput.txt"
: >"$thr"
sizes="5000000"
[[ $large == 1 ]] && sizes="$sizes 50000000"
for n in $sizes; do
  # sigma = 0.05 % of the diagonal at 5 M points, scaled with the spacing (1 / sqrt(n)) so every
  # size has the same noise relative to its spacing (about twice it): at a fixed fraction of
  # the diagonal 50 M points would be a shell of noise six spacings thick, and no plane.
  noise="$(python3 -c "print(0.0005 * (5e6 / $n) ** 0.5)")"
  "$bench" make-store bumpy-torus "$n" "$noise" "$work/in-$n.store"
  /usr/bin/time -v "$cli" normals "$work/in-$n.store" "$work/out-$n.store" \
    --report "$work/r-$n.json" 2>"$work/time-$n.txt" >/dev/null || { cat "$work/time-$n.txt"; exit 1; }
  python3 - "$n" "$work/r-$n.json" "$work/time-$n.txt" >>"$thr" <<'EOF'
import json, re, sys
n, report, timing = sys.argv[1], json.load(open(sys.argv[2])), open(sys.argv[3]).read()
def field(name):
    m = re.search(re.escape(name) + r":\s*([0-9.:]+)", timing)
    return m.group(1) if m else "?"
user, sys_ = float(field("User time (seconds)")), float(field("System time (seconds)"))
s = report["seconds"]
print(n, report["k"], report["blocks"], "%.1f" % s["total"], "%.0f" % report["points_per_second"],
      "%.0f" % (int(n) / (user + sys_)), "%.1f" % (report["peak_private_bytes"] / 2**20),
      "%.1f" % (int(field("Maximum resident set size (kbytes)")) / 1024),
      "%.1f" % s["bsp"], "%.1f" % s["estimate"], "%.2f" % s["orient"], "%.1f" % s["write"],
      report["components"], report["unconfident"], report["widened_blocks"],
      report["brute_force_points"], field("Percent of CPU this job got"))
EOF
  tail -1 "$thr"
  rm -rf "$work/in-$n.store" "$work/out-$n.store"
done

python3 - "$acc" "$ref" "$thr" "$nproc_" >"$out" <<'EOF'
import sys
acc = [l.split() for l in open(sys.argv[1]) if l.strip()]
ref = [l.split() for l in open(sys.argv[2]) if l.strip()]
thr = [l.split() for l in open(sys.argv[3]) if l.strip()]
print("# Normals: measured figures\n")
print("Written by `scripts/bench-normals.sh` (out-of-core path, `normals/out_of_core.hpp`) on a "
      f"{sys.argv[4]}-core machine shared with other jobs: CPU seconds are the figure to trust "
      "for speed.\n")
print("## Angular error against the exact normals, noise sigma = 0.1 % of the diagonal\n")
print("Generated surfaces, positions only, blocks of 4 096 points (many blocks), propagated "
      "orientation. Median and 95th percentile of the unsigned angle to the exact normal; "
      "\"outward\" is the fraction oriented like the exact (outward / upward) normal.\n")
print("| shape | points | k | median | 95th pct | outward | unconfident | blocks |")
print("|---|---|---|---|---|---|---|---|")
for s, n, sig, k, med, p95, out, unc, blocks, pieces, secs in acc:
    print(f"| {s} | {int(n):,} | {k} | {float(med):.2f}° | {float(p95):.2f}° | {float(out):.3f} % | {unc} | {blocks} |")
if ref:
    print("\n## libcgal-demo point sets that ship with normals\n")
    print("Positions only in, compared with the shipped normal of the same point (unsigned angle; "
          "\"same orientation\": within 90° of the shipped one). No viewpoint: propagation.\n")
    print("| set | k | points | median | 95th pct | same orientation | components | unconfident |")
    print("|---|---|---|---|---|---|---|---|")
    for k, name, n, med, p95, same, comp, unc in ref:
        print(f"| {name} | {k} | {int(n):,} | {float(med):.2f}° | {float(p95):.2f}° | {float(same):.1f} % | {comp} | {unc} |")
print("\n## Throughput and peak memory\n")
print("`specstream normals IN.store OUT.store` (default `--memory 1GiB`, k = 48, blocks of 65 536 "
      "points, propagation) on a generated bumpy torus without normals, points in random order, "
      "sigma = 0.05 % of the diagonal at 5 M points and scaled like the spacing (1/sqrt(n)) for "
      "other sizes. Peak private = largest RssAnon sampled; max RSS from `/usr/bin/time -v` "
      "(includes mapped store pages).\n")
print("| points | k | blocks | wall s | points/s (wall) | points per CPU s | peak private | max RSS | BSP s | estimate s | orient s | write s | components | unconfident | CPU use |")
print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
for n, k, blocks, wall, pps, ppc, priv, rss, bsp, est, ori, wr, comp, unc, wid, brute, cpu in thr:
    print(f"| {int(n):,} | {k} | {blocks} | {wall} | {int(pps):,} | {int(ppc):,} | {priv} MiB | {rss} MiB | {bsp} | {est} | {ori} | {wr} | {comp} | {unc} | {cpu} |")
EOF
echo
cat "$out"

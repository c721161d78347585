#!/usr/bin/env bash
# Resume benchmark (issue 6): one >= 50 M point job run uninterrupted, and the same job
# SIGKILLed three times — at about 20 %, 50 % and 80 % of the uninterrupted run's duration,
# counted in the killed runs' own elapsed time — and resumed after each kill. Table: wall time
# of every run against the uninterrupted one, where each kill landed (phase and items the
# engine had finished, from SPECSTREAM_TRACE), where the next run continued (its report's
# per-phase resumed_from), the work redone per kill, and the final output's sha256 against the
# uninterrupted run's. Writes docs/benchmarks/resume.md.
#   scripts/bench-resume.sh [POINTS]             (default 50M)
# SPECSTREAM, BENCH_DIR (default /work/bench-engine), MEMORY (default 1GiB), KEEP_INPUTS as in
# scripts/bench-engine.sh. About 200 bytes per point of free disk (two jobs are alive at once
# only briefly: the reference job is deleted before the killed one starts).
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
memory=${MEMORY:-1GiB}
size=${1:-50M}
mkdir -p "$work"
in="$work/torus-$size.ply"
tag="$work/resume-$size"
if [ ! -f "$in" ]; then
  echo "== generating $size points"
  "$ss" -q generate --shape bumpy-torus --points "$size" --noise 0.001 --seed 1 --out "$in"
fi
rm -rf "$tag".* "$tag"-*
now() { date +%s.%N; }

# The uninterrupted run.
uptime > "$tag.load-ref.txt"
echo "== uninterrupted run ($(cat "$tag.load-ref.txt"))"
t0=$(now)
"$ss" -q run "$in" "$tag.ref.ply" --job "$tag.ref.job" --memory "$memory" --report "$tag.ref.json"
t1=$(now)
echo "$t1 - $t0" | bc > "$tag.ref.seconds"
sha256sum "$tag.ref.ply" | cut -d' ' -f1 > "$tag.ref.sha"
rm -rf "$tag.ref.job" "$tag.ref.ply"
ref=$(cat "$tag.ref.seconds")

# Killed three times, resumed after each kill; the fourth run finishes.
job="$tag.killed.job"
out="$tag.killed.ply"
elapsed=0
k=0
for frac in 0.2 0.5 0.8 end; do
  k=$((k + 1))
  uptime > "$tag-$k.load.txt"
  : > "$tag-$k.trace"
  t0=$(now)
  : > "$tag-$k.resumelog"
  SPECSTREAM_TRACE="$tag-$k.trace" SPECSTREAM_RESUME_LOG="$tag-$k.resumelog" "$ss" -q run "$in" "$out" --job "$job" --memory "$memory" \
    --report "$tag-$k.json" &
  pid=$!
  if [ "$frac" != end ]; then
    delay=$(echo "$ref * $frac - $elapsed" | bc -l)
    echo "== run $k: SIGKILL after $delay s ($(cat "$tag-$k.load.txt"))"
    # Kill on time unless the run ended first (then it is not a kill).
    end=$(echo "$t0 + $delay" | bc -l)
    while kill -0 "$pid" 2>/dev/null && [ "$(echo "$(now) < $end" | bc -l)" = 1 ]; do sleep 0.2; done
    if kill -9 "$pid" 2>/dev/null; then
      cp "$tag-$k.trace" "$tag-$k.trace-at-kill"
      wait "$pid" || true
    else
      wait "$pid" || true
    fi
  else
    echo "== run $k: to the end ($(cat "$tag-$k.load.txt"))"
    wait "$pid"
  fi
  t1=$(now)
  echo "$t1 - $t0" | bc > "$tag-$k.seconds"
  elapsed=$(echo "$elapsed + $(cat "$tag-$k.seconds")" | bc -l)
done
sha256sum "$out" | cut -d' ' -f1 > "$tag.killed.sha"
du -sb "$job" | cut -f1 > "$tag.du-job.txt"
rm -rf "$job" "$out"
[ "${KEEP_INPUTS:-0}" = 1 ] || rm -f "$in"

python3 - "$tag" "$memory" <<'PY'
import datetime, json, os, sys
tag, memory = sys.argv[1], sys.argv[2]
rd = lambda p: open(p).read().strip()
ref = json.load(open(tag + '.ref.json'))
ref_s = float(rd(tag + '.ref.seconds'))
per_item = {p['phase']: p['seconds'] / max(1, p['items']) for p in ref['phases']}
unit = {'import': 'points', 'bsp': 'items handled', 'layout': 'blocks', 'records': 'patches',
        'filter': 'patches'}
runs = []
k = 1
while os.path.exists(f"{tag}-{k}.seconds"):
    runs.append(k); k += 1
out = ["| run | wall | load before | killed in | finished at the kill | next run continued from | redone | redone (s, est.) |",
       "|---|---:|---|---|---:|---:|---:|---:|"]
total = 0.0; redo_total = 0.0
for i, k in enumerate(runs):
    s = float(rd(f"{tag}-{k}.seconds")); total += s
    load = rd(f"{tag}-{k}.load.txt").split('load average:')[1].split(',')[0].strip()
    kill = f"{tag}-{k}.trace-at-kill"
    if not os.path.exists(kill):
        out.append(f"| {k} (finished) | {s:.1f} s | {load} | | | | | |")
        continue
    words = rd(kill).split()
    phase, items = (words[0], int(words[1])) if len(words) >= 2 else ('start', 0)
    # Where the next run continued: the first "<phase> <from>" line its engine logged for
    # that phase (SPECSTREAM_RESUME_LOG; the run report says the same, but a killed run
    # writes none).
    frm = 0
    for line in open(f"{tag}-{runs[i + 1]}.resumelog"):
        w = line.split()
        if len(w) == 2 and w[0] == phase:
            frm = int(w[1]); break
    if phase == 'bsp':
        # The BSP journals its own units (streamed split groups, distribution, blocks); its
        # trace moves at those, so the difference is the work the kill lost, in items handled.
        redo_items = f"{max(0, items - frm):,} items handled"
        redo_s = None
    else:
        redo = max(0, items - frm)
        redo_items = f"{redo:,} {unit.get(phase, 'items')}"
        redo_s = redo * per_item.get(phase, 0.0)
    if redo_s is not None: redo_total += redo_s
    out.append(f"| {k} (SIGKILL) | {s:.1f} s | {load} | {phase} | {items:,} {unit.get(phase, '')} | "
               f"{frm:,} | {redo_items} | {'' if redo_s is None else f'{redo_s:.1f}'} |")
same = rd(tag + '.ref.sha') == rd(tag + '.killed.sha')
load_ref = rd(tag + '.load-ref.txt').split('load average:')[1].split(',')[0].strip()
out.append(f"| **all four runs** | **{total:.1f} s** | | | | | | |")
out.append(f"| uninterrupted run | {ref_s:.1f} s | {load_ref} | | | | | |")
table = "\n".join(out)
summary = (f"Total {total:.1f} s against {ref_s:.1f} s uninterrupted ({100 * (total / ref_s - 1):+.0f} %); "
           f"output sha256 {'equal to' if same else 'DIFFERENT FROM'} the uninterrupted run's "
           f"({rd(tag + '.killed.sha')[:16]}…).")
print(table); print(summary)
doc = ["# Resume benchmark (issue 6)", "",
       f"Measured {datetime.date.today()}, {os.cpu_count()} cores shared with other work (load "
       f"averages in the table). One job of {ref['points']:,} generated points "
       "(`specstream generate --shape bumpy-torus --noise 0.001 --seed 1`) through "
       f"`specstream run IN OUT --job J --memory {memory}`: once uninterrupted, and once "
       "SIGKILLed three times (at about 20 %, 50 % and 80 % of the uninterrupted duration, "
       "counted in the killed runs' own time) with the same command run again after each kill.",
       "", "Reproduce: `scripts/bench-resume.sh 50M`. 'Finished at the kill' is what the engine "
       "had finished (SPECSTREAM_TRACE); 'continued from' is the item the next run's "
       "engine continued that phase from (SPECSTREAM_RESUME_LOG, the same as a run report's "
       "`resumed_from`); their difference is the work the kill cost (finished but not yet "
       "journaled: at most one unit, --unit-points (default 4,194,304) points, or one layout "
       "unit of blocks, plus the units in flight). The BSP journals its own units (a group of "
       "streamed splits, distributed points, emitted blocks; docs/resume.md).", "",
       table, "", summary, ""]
open("docs/benchmarks/resume.md", "w").write("\n".join(doc))
PY

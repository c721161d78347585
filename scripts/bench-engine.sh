#!/usr/bin/env bash
# Scale benchmark of the out-of-core engine (issue 5): generated noisy bumpy tori of 20 M, 50 M
# and 200 M points through the whole resumable pipeline (`specstream run`, --memory 1GiB), then
# the persisted layout filtered again (`specstream filter JOB`). Per size: seconds and CPU
# seconds per phase, points/s, peak private memory (the run report's RssAnon peak, per phase
# from /proc, and /usr/bin/time's max RSS, which also counts mapped file pages), the job
# directory's size and the peak disk use. Prints the table and writes docs/benchmarks/engine.md.
#   scripts/bench-engine.sh [SIZES...]          (default: 20M 50M 200M, run in this order)
# SPECSTREAM=path/to/specstream uses that binary (default: build/bin/specstream after a build).
# BENCH_DIR (default /work/bench-engine) holds inputs, jobs and outputs: it needs about
# 190 bytes per point free (36 B/point input PLY, ~150 B/point job at its widest, the output);
# /tmp may be too small. KEEP_INPUTS=1 keeps the generated inputs, otherwise every input, job
# and output is deleted once its size is measured. MEMORY (default 1GiB) is the budget.
# The machine is shared: the load average before each run is recorded, and the CPU seconds per
# phase are the figure that does not depend on it.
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
mkdir -p "$work"
sizes=("$@")
[ ${#sizes[@]} -eq 0 ] && sizes=(20M 50M 200M)

# Runs a command with SPECSTREAM_TRACE set and samples it every 0.2 s: wall and CPU seconds
# and peak RssAnon per phase (the phase is the trace file's first word), the peak disk use of
# the given paths. Writes OUT.json.
cat > "$work/monitor.py" <<'PY'
import json, os, subprocess, sys, time
out, watch, cmd = sys.argv[1], sys.argv[2].split(':'), sys.argv[3:]
trace = out + '.trace'
open(trace, 'w').close()
env = dict(os.environ, SPECSTREAM_TRACE=trace)
tck = os.sysconf('SC_CLK_TCK')
def disk(paths):
    total = 0
    for p in paths:
        if os.path.isfile(p):
            total += os.stat(p).st_blocks * 512
        elif os.path.isdir(p):
            for d, _, files in os.walk(p):
                for f in files:
                    try: total += os.lstat(os.path.join(d, f)).st_blocks * 512
                    except OSError: pass
    return total
def partials(paths):
    return paths + [p + '.partial' for p in paths]
p = subprocess.Popen(cmd, env=env)
t0 = last_t = time.time(); last_cpu = 0.0; cur = 'start'; ph = {}; peak_disk = 0; n = 0
while p.poll() is None:
    time.sleep(0.2)
    try:
        st = open(f'/proc/{p.pid}/stat').read().rsplit(')', 1)[1].split()
        cpu = (int(st[11]) + int(st[12])) / tck
        anon = 0
        for line in open(f'/proc/{p.pid}/status'):
            if line.startswith('RssAnon:'): anon = int(line.split()[1]) * 1024
    except Exception:
        continue
    n += 1
    if n % 10 == 0: peak_disk = max(peak_disk, disk(partials(watch)))
    now = time.time()
    try: newp = (open(trace).read().split() or ['start'])[0]
    except Exception: newp = cur
    d = ph.setdefault(cur, {'wall': 0.0, 'cpu': 0.0, 'peak_anon': 0})
    d['wall'] += now - last_t; d['cpu'] += cpu - last_cpu
    d['peak_anon'] = max(d['peak_anon'], anon)
    cur, last_t, last_cpu = newp, now, cpu
peak_disk = max(peak_disk, disk(partials(watch)))
json.dump({'rc': p.returncode, 'wall': time.time() - t0, 'cpu': last_cpu, 'phases': ph,
           'peak_disk': peak_disk}, open(out, 'w'), indent=1)
sys.exit(p.returncode)
PY

runs=()
for size in "${sizes[@]}"; do
  in="$work/torus-$size.ply"
  job="$work/torus-$size.job"
  out="$work/torus-$size.out.ply"
  out2="$work/torus-$size.filter.ply"
  tag="$work/torus-$size"
  if [ ! -f "$in" ]; then
    echo "== generating $size points"
    "$ss" -q generate --shape bumpy-torus --points "$size" --noise 0.001 --seed 1 --out "$in"
  fi
  rm -rf "$job" "$out" "$out2"
  df -B1 --output=avail "$work" | tail -1 > "$tag.df.txt"
  uptime > "$tag.load-run.txt"
  echo "== run $size ($(cat "$tag.load-run.txt"))"
  /usr/bin/time -v -o "$tag.time-run.txt" python3 "$work/monitor.py" "$tag.mon-run.json" \
    "$job:$out" "$ss" -q run "$in" "$out" --job "$job" --memory "$memory" \
    --report "$tag.run.json"
  du -sb "$job" | cut -f1 > "$tag.du-job.txt"
  du -sb "$in" | cut -f1 > "$tag.du-in.txt"
  sha256sum "$out" | cut -d' ' -f1 > "$tag.sha-run.txt"
  rm -f "$out"
  uptime > "$tag.load-filter.txt"
  echo "== filter the persisted layout, $size ($(cat "$tag.load-filter.txt"))"
  /usr/bin/time -v -o "$tag.time-filter.txt" python3 "$work/monitor.py" \
    "$tag.mon-filter.json" "$out2" "$ss" -q filter "$job" "$out2" --memory "$memory" \
    --report "$tag.filter.json"
  sha256sum "$out2" | cut -d' ' -f1 > "$tag.sha-filter.txt"
  rm -rf "$out2" "$job"
  [ "${KEEP_INPUTS:-0}" = 1 ] || rm -f "$in"
  runs+=("$tag")
done

python3 - "$memory" "${runs[@]}" <<'PY'
import datetime, json, os, platform, re, subprocess, sys
memory, tags = sys.argv[1], sys.argv[2:]
def rd(p): return open(p).read().strip()
def maxrss(p): return int(re.search(r'Maximum resident set size \(kbytes\): (\d+)', rd(p)).group(1)) * 1024
def load(p): return rd(p).split('load average:')[1].strip()
rows = []
for t in tags:
    r = json.load(open(t + '.run.json')); f = json.load(open(t + '.filter.json'))
    mr = json.load(open(t + '.mon-run.json')); mf = json.load(open(t + '.mon-filter.json'))
    rows.append(dict(t=t, r=r, f=f, mr=mr, mf=mf, rss_run=maxrss(t + '.time-run.txt'),
                     rss_filter=maxrss(t + '.time-filter.txt'), du_job=int(rd(t + '.du-job.txt')),
                     du_in=int(rd(t + '.du-in.txt')), load_run=load(t + '.load-run.txt'),
                     load_filter=load(t + '.load-filter.txt'),
                     same=rd(t + '.sha-run.txt') == rd(t + '.sha-filter.txt')))
M = lambda b: f"{b / 2**20:,.0f} MiB"
G = lambda b: f"{b / 1e9:.1f} GB"
out = []
hdr = "| | " + " | ".join(f"{x['r']['points']/1e6:,.0f} M points" for x in rows) + " |"
out += [hdr, "|---|" + "---:|" * len(rows)]
def row(name, fn): out.append(f"| {name} | " + " | ".join(fn(x) for x in rows) + " |")
row("patches / blocks", lambda x: f"{x['r']['patches']:,} / {x['r']['blocks']:,}")
for ph in ["import", "bsp", "layout", "records", "filter"]:
    def cell(x, ph=ph):
        s = next((p['seconds'] for p in x['r']['phases'] if p['phase'] == ph), 0.0)
        c = x['mr']['phases'].get(ph, {}).get('cpu', 0.0)
        return f"{s:,.1f} s ({c:,.1f} s CPU)"
    row(f"{ph} (wall, CPU)", cell)
row("**whole run** (wall, CPU)", lambda x: f"**{x['r']['seconds']['total']:,.1f} s** ({x['mr']['cpu']:,.1f} s CPU)")
row("**points/s end to end**", lambda x: f"**{x['r']['points']/x['r']['seconds']['total']/1e6:.2f} M**")
row("points per CPU second", lambda x: f"{x['r']['points']/x['mr']['cpu']/1e6:.2f} M")
row("peak private memory (run report)", lambda x: f"{M(x['r']['peak_private_memory_bytes'])} of {M(x['r']['memory_budget_bytes'])}")
for ph in ["import", "bsp", "layout", "records", "filter"]:
    row(f"  peak RssAnon in {ph}", lambda x, ph=ph: M(x['mr']['phases'].get(ph, {}).get('peak_anon', 0)))
row("max RSS (time -v, incl. mapped file pages)", lambda x: M(x['rss_run']))
row("re-filter persisted layout (wall, CPU)", lambda x: f"{x['f']['seconds']['total']:,.1f} s ({x['mf']['cpu']:,.1f} s CPU)")
row("**re-filter points/s**", lambda x: f"**{x['f']['points_in']/x['f']['seconds']['total']/1e6:.2f} M**")
row("re-filter peak private memory", lambda x: M(x['f']['peak_private_memory_bytes']))
row("re-filter output = run output", lambda x: "yes" if x['same'] else "NO")
row("input PLY on disk", lambda x: G(x['du_in']))
row("job directory after the run", lambda x: f"{G(x['du_job'])} ({x['du_job']/x['r']['points']:.0f} B/point)")
row("peak disk (job + output, sampled)", lambda x: f"{G(x['mr']['peak_disk'])} ({x['mr']['peak_disk']/x['r']['points']:.0f} B/point)")
row("disk the run estimated it needs", lambda x: G(x['r']['disk_needed_bytes']))
row("load average before run / re-filter", lambda x: f"{x['load_run']} / {x['load_filter']}")
table = "\n".join(out)
print(table)
cpu = subprocess.run(['sh', '-c', "grep -m1 'model name' /proc/cpuinfo | cut -d: -f2"],
                     capture_output=True, text=True).stdout.strip()
mem = subprocess.run(['sh', '-c', "free -g | awk '/Mem:/{print $2}'"], capture_output=True,
                     text=True).stdout.strip()
first, last = rows[0], rows[-1]
ratio = last['r']['peak_private_memory_bytes'] / max(1, first['r']['peak_private_memory_bytes'])
doc = ["# Engine scale benchmark (issue 5)", "",
       f"Measured {datetime.date.today()} on {os.cpu_count()} cores ({cpu}), {mem} GiB RAM, "
       f"{platform.system()} {platform.release()}, shared with other work (load averages in the "
       "table: on this 2-core machine a load of 8 leaves the benchmark about a quarter of the "
       "CPU, which is why CPU seconds are given beside every wall time).", "",
       "Inputs: `specstream generate --shape bumpy-torus --points N --noise 0.001 --seed 1` "
       "(binary PLY with normals, 36 bytes/point). Commands, per size:", "",
       "```",
       f"specstream run torus-N.ply out.ply --job torus-N.job --memory {memory} --report run.json",
       f"specstream filter torus-N.job out2.ply --memory {memory} --report filter.json",
       "```", "",
       "Reproduce with `scripts/bench-engine.sh [SIZES...]`. CPU seconds and peak RssAnon per "
       "phase are sampled from /proc every 0.2 s (the phase is the one SPECSTREAM_TRACE names).",
       "", table, "",
       f"Peak private memory {M(last['r']['peak_private_memory_bytes'])} at the largest size "
       f"against {M(first['r']['peak_private_memory_bytes'])} at the smallest "
       f"({100 * (ratio - 1):+.0f} %).", ""]
open("docs/benchmarks/engine.md", "w").write("\n".join(doc))
PY

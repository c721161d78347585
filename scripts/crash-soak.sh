#!/usr/bin/env bash
# Crash soak (issue 6, reliability plan R1 "kill anywhere, resume"): one job SIGKILLed KILLS
# times at seeded-random moments spread over every phase (import, bsp, layout, records,
# filter), re-run with the same command after every kill, until it completes. 1 in 4 resumes
# is killed again soon after it starts (a "compound" kill, 0.2-1 s after the process started,
# which lands in its startup and resume checks). Checks: the final PLY's sha256 equals an
# uninterrupted run's, its point count too, and `specstream verify JOB` is clean. Table:
# kills per phase, compound kills, soak wall time against the uninterrupted run, and per
# phase the max and median work a kill cost (items finished at the kill, from SPECSTREAM_TRACE,
# minus the item the next run continued that phase from, from SPECSTREAM_RESUME_LOG).
# Writes docs/benchmarks/crash-soak.md (or $DOC).
#   scripts/crash-soak.sh [POINTS] [KILLS]               (default 50M 200)
# SPECSTREAM (binary; default: built by scripts/setup.sh), BENCH_DIR (default
# /work/bench-engine), MEMORY (default 1GiB), SEED (default 1; the kill schedule's seed, the
# input's is always 1), KEEP_INPUTS=1 keeps the generated input, DOC (default
# docs/benchmarks/crash-soak.md), SIGNAL=INT or TERM (default KILL) sends that signal instead
# and reports the exit codes and how long each run took to stop (R13). About 200 bytes per
# point of free disk; the reference job
# is deleted before the soaked one starts.
#
# Kill schedule. The uninterrupted run's report gives each phase's seconds; laid end to end they
# make a reference timeline. The KILLS - KILLS/4 plain kills get target moments on it: each
# phase gets a share proportional to its seconds (largest remainder, at least one per phase
# when there are enough kills), drawn one per equal stratum of the phase. A run is started;
# once its engine logs where it continues (the first SPECSTREAM_RESUME_LOG line, position p on
# the timeline, after its resume checks), it is SIGKILLed after (target - p) x rho seconds,
# rho being the wall/reference speed ratio measured on earlier kills (the median of the last
# five in the target's phase, else of all phases, else 1; clamped to 0.5-5). A
# target already passed (an earlier kill landed late) is replaced by a draw uniform over
# (0, remaining timeline / (plain kills left + 1)). KILLS/4 of the resumes, chosen at random,
# are compound kills instead. A run that completes before its kill ends the soak; the number
# of kills delivered is reported.
# Work lost to a kill (s, est.): the wall time since the newest item the run had finished
# (the monitor polls the trace every 10 ms; the whole run if it finished none) plus the redo
# in items x the reference's seconds per item of that phase.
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
seed=${SEED:-1}
size=${1:-50M}
kills=${2:-200}
doc=${DOC:-docs/benchmarks/crash-soak.md}
mkdir -p "$work"
in="$work/torus-$size.ply"
tag="$work/soak-$size"
if [ ! -f "$in" ]; then
  echo "== generating $size points"
  "$ss" -q generate --shape bumpy-torus --points "$size" --noise 0.001 --seed 1 --out "$in"
fi
rm -rf "$tag".* "$tag"-*
now() { date +%s.%N; }
# The vertex count in a PLY header.
ply_count() {
  python3 -c 'import sys
for l in open(sys.argv[1], "rb"):
    if l.startswith(b"element vertex "): print(int(l.split()[2])); break
    if l.startswith(b"end_header"): print(0); break' "$1"
}

# The uninterrupted reference.
uptime > "$tag.load-ref.txt"
echo "== uninterrupted run ($(cat "$tag.load-ref.txt"))"
t0=$(now)
"$ss" -q run "$in" "$tag.ref.ply" --job "$tag.ref.job" --memory "$memory" --report "$tag.ref.json"
t1=$(now)
echo "$t1 - $t0" | bc > "$tag.ref.seconds"
sha256sum "$tag.ref.ply" | cut -d' ' -f1 > "$tag.ref.sha"
ply_count "$tag.ref.ply" > "$tag.ref.count"
rm -rf "$tag.ref.job" "$tag.ref.ply"
echo "   $(cat "$tag.ref.seconds") s, sha256 $(cut -c1-16 "$tag.ref.sha")…"

# The soak: the monitor starts, kills and restarts the job, and records every kill.
job="$tag.job"
out="$tag.out.ply"
uptime > "$tag.load-soak.txt"
echo "== soak: $kills kills, seed $seed ($(cat "$tag.load-soak.txt"))"
soak_rc=0
python3 - "$ss" "$in" "$out" "$job" "$memory" "$tag" "$kills" "$seed" <<'PY' || soak_rc=$?
import json, os, random, signal, statistics, subprocess, sys, time
# SIGNAL=INT or TERM soaks the graceful stop instead (reliability plan R13): the run must
# journal its unit in flight and exit 130 / 143 within 2 s; the resume is checked the same way.
SIG = getattr(signal, 'SIG' + os.environ.get('SIGNAL', 'KILL'))
ss, inp, out, job, memory, tag, kills, seed = sys.argv[1:9]
kills, seed = int(kills), int(seed)
rng = random.Random(seed)
ref = json.load(open(tag + '.ref.json'))
ref_s = float(open(tag + '.ref.seconds').read())
order = ['import', 'bsp', 'layout', 'records', 'filter']

# The reference timeline: the phases' seconds end to end.
phases = [p for p in ref['phases'] if not p['skipped']]
start, sec, total_items = {}, {}, {}
t = 0.0
for p in phases:
    start[p['phase']] = t; sec[p['phase']] = p['seconds']; total_items[p['phase']] = p['items']
    t += p['seconds']
t_end = t
def pos(phase, items):
    if phase not in start: return 0.0
    return start[phase] + sec[phase] * min(1.0, items / max(1, total_items[phase]))

# Which kills are compound (never the first: it is not a resume), and the plain kills' targets.
n_comp = kills // 4 if kills >= 2 else 0
compound = set(rng.sample(range(2, kills + 1), n_comp)) if n_comp else set()
n_plain = kills - n_comp
names = [p['phase'] for p in phases if p['seconds'] > 0]
share = {n: n_plain * sec[n] / t_end for n in names}
floor = 1 if n_plain >= len(names) else 0
alloc = {n: max(floor, int(share[n])) for n in names}
while sum(alloc.values()) > n_plain:  # the minimums overshot: take from the largest
    alloc[max((n for n in names if alloc[n] > floor), key=lambda n: alloc[n])] -= 1
while sum(alloc.values()) < n_plain:  # largest remainder first
    alloc[max(names, key=lambda n: share[n] - alloc[n])] += 1
targets = []
for n in names:
    span = sec[n] * (0.95 if n == names[-1] else 1.0)  # not past the end of the job
    for j in range(alloc[n]):
        targets.append(start[n] + span * (j + rng.random()) / alloc[n])
targets.sort()

def lines(path):
    try:
        with open(path) as f: txt = f.read()
    except FileNotFoundError:
        return []
    res = []
    for l in txt.split('\n')[:-1]:  # only complete lines
        w = l.split()
        if len(w) == 2: res.append((w[0], int(w[1])))
    return res
def trace(path):
    try:
        w = open(path).read().split()
    except FileNotFoundError:
        return None
    return (w[0], int(w[1])) if len(w) >= 2 else None

runs, ratios = [], {}  # wall/reference speed ratios by phase
delivered, plain_done = 0, 0
timeout = max(300.0, 5 * ref_s)
status = 'completed'
soak_t0 = time.monotonic()
proc = None
try:
    while True:
        r = len(runs) + 1
        tr, rl = f"{tag}-{r}.trace", f"{tag}-{r}.resumelog"
        open(tr, 'w').close(); open(rl, 'w').close()
        k = delivered + 1 if delivered < kills else None
        kind = None if k is None else ('compound' if k in compound else 'plain')
        env = dict(os.environ, SPECSTREAM_TRACE=tr, SPECSTREAM_RESUME_LOG=rl)
        t0 = time.monotonic()
        proc = subprocess.Popen([ss, '-q', 'run', inp, out, '--job', job, '--memory', memory],
                                env=env)
        rec = {'run': r, 'kind': kind or 'final', 'killed': False}
        kill_at = None
        last_trace, last_change = '', t0
        if kind == 'compound':
            kill_at = t0 + rng.uniform(0.2, 1.0)
        while proc.poll() is None:
            tnow = time.monotonic()
            try:
                cur = open(tr).read()
            except OSError:
                cur = last_trace
            if cur != last_trace: last_trace, last_change = cur, tnow
            if tnow - t0 > timeout:
                kill_at = tnow; status = f'run {r} hung for {timeout:.0f} s'; break
            if kind == 'plain' and kill_at is None:
                ls = lines(rl)
                if ls:
                    ph, frm = ls[0]
                    p = pos(ph, frm)
                    rec['startup_s'] = tnow - t0
                    tgt = targets[plain_done]
                    if tgt <= p:
                        left = sum(1 for x in targets[plain_done:] if x > p)
                        tgt = p + rng.uniform(0, (t_end - p) / (left + 1))
                    # The ratio measured in the target's phase (a resumed phase repeats its
                    # setup, so phases differ), else the median over all phases, else 1.
                    tph = next((n for n in reversed(order) if n in start and start[n] <= tgt),
                               'import')
                    rs = ratios.get(tph) or [x for v in ratios.values() for x in v]
                    rho = min(5.0, max(0.5, statistics.median(rs[-5:]))) if rs else 1.0
                    rec.update(target=tgt, from_pos=p, rho=rho)
                    kill_at = tnow + (tgt - p) * rho
            if kill_at is not None and tnow >= kill_at: break
            time.sleep(0.01)
        if proc.poll() is None:
            proc.send_signal(SIG)
            tk = time.monotonic()
            try:
                proc.wait(timeout=30)
            except subprocess.TimeoutExpired:  # never stopped: counted, then killed
                proc.send_signal(signal.SIGKILL)
                proc.wait()
                rec['hung'] = True
            rec['exit_s'] = time.monotonic() - tk
            rec['killed'] = True
            # Work in flight: the time since the newest finished item (since the start if none).
            rec['since_step_s'] = tk - last_change
        rc = proc.returncode
        proc = None
        rec['seconds'] = time.monotonic() - t0
        rec['rc'] = rc
        rec['trace'] = trace(tr)
        rec['resume_log'] = lines(rl)
        runs.append(rec)
        if rec['killed']:
            delivered += 1
            if kind == 'plain':
                plain_done += 1
                # Speed ratio: wall seconds per reference second of work finished (the BSP's
                # trace moves in coarse steps in core, so its kills are not used).
                trc, ls = rec['trace'], rec['resume_log']
                if trc and ls and trc[0] != 'bsp' and 'startup_s' in rec:
                    done_ref = pos(*trc) - pos(*ls[0])
                    if done_ref > 0.1:
                        ratios.setdefault(trc[0], []).append(
                            (rec['seconds'] - rec['startup_s']) / done_ref)
            at = rec['trace'] or (rec['resume_log'][-1] if rec['resume_log'] else ('startup', 0))
            print(f"   kill {delivered:3d} ({kind:8s}) after {rec['seconds']:6.2f} s: "
                  f"{at[0]} {at[1]:,}", flush=True)
            if status != 'completed': break
            continue
        if rc != 0:
            status = f'run {r} exited with {rc} without being killed'
        elif k is not None:
            print(f"   run {r} completed before its kill ({delivered} of {kills} delivered)")
        break
finally:
    if proc is not None and proc.poll() is None:
        proc.send_signal(signal.SIGKILL); proc.wait()
soak_s = time.monotonic() - soak_t0
for r in runs:
    for f in (f"{tag}-{r['run']}.trace", f"{tag}-{r['run']}.resumelog"):
        if os.path.exists(f): os.remove(f)
json.dump({'status': status, 'soak_seconds': soak_s, 'kills_asked': kills, 'seed': seed,
           'compound': sorted(compound), 'targets': targets, 'alloc': alloc, 'runs': runs,
           'ratios': ratios}, open(tag + '.soak.json', 'w'), indent=1)
print(f"   soak: {status}, {delivered} kills, {soak_s:.1f} s")
sys.exit(0 if status == 'completed' else 1)
PY

# The checks.
sha_ok=0; verify_ok=0; count_ok=0
if [ "$soak_rc" = 0 ] && [ -f "$out" ]; then
  sha256sum "$out" | cut -d' ' -f1 > "$tag.out.sha"
  [ "$(cat "$tag.out.sha")" = "$(cat "$tag.ref.sha")" ] && sha_ok=1
  ply_count "$out" > "$tag.out.count"
  [ "$(cat "$tag.out.count")" = "$(cat "$tag.ref.count")" ] && count_ok=1
  if "$ss" verify "$job" > "$tag.verify.txt" 2>&1; then verify_ok=1; fi
else
  echo "none" > "$tag.out.sha"; echo 0 > "$tag.out.count"; : > "$tag.verify.txt"
fi
du -sb "$job" 2>/dev/null | cut -f1 > "$tag.du-job.txt" || echo 0 > "$tag.du-job.txt"
rm -rf "$job" "$out" "$out.partial" "$tag.ref.job" "$tag.ref.ply"
[ "${KEEP_INPUTS:-0}" = 1 ] || rm -f "$in"

python3 - "$tag" "$memory" "$size" "$doc" "$sha_ok" "$verify_ok" "$count_ok" <<'PY'
import collections, datetime, json, os, statistics, sys
tag, memory, size, doc_path = sys.argv[1:5]
sha_ok, verify_ok, count_ok = (a == '1' for a in sys.argv[5:8])
rd = lambda p: open(p).read().strip()
ref = json.load(open(tag + '.ref.json'))
soak = json.load(open(tag + '.soak.json'))
ref_s = float(rd(tag + '.ref.seconds'))
order = ['startup', 'import', 'bsp', 'layout', 'records', 'filter']
unit = {'startup': '', 'import': 'points', 'bsp': 'points handled', 'layout': 'blocks',
        'records': 'patches', 'filter': 'patches'}
points = ref['points']
pts_per_patch = points / max(1, ref['patches'])
block_points = 65536
def as_points(phase, n):
    if phase == 'layout': return n * block_points
    if phase in ('records', 'filter'): return n * pts_per_patch
    return n
runs = soak['runs']
kills = []
for i, r in enumerate(runs):
    if not r['killed']: continue
    # Where the kill landed: the newest item finished (trace); a run that finished none
    # landed where it had continued (its last resume-log line), or in its startup.
    if r['trace']: phase, items = r['trace']
    elif r['resume_log']: phase, items = r['resume_log'][-1]
    else: phase, items = 'startup', 0
    # Where the job continued: the first later run that logged anything.
    nxt = next((q for q in runs[i + 1:] if q['resume_log']), None)
    cont, redo, note = None, 0, ''
    if phase != 'startup' and nxt:
        cont = nxt['resume_log'][0]
        if cont[0] == phase:
            redo = max(0, items - cont[1])
        elif order.index(cont[0]) > order.index(phase):
            redo = 0  # the phase had completed
        else:
            redo = items; note = f'restarted at {cont[0]} {cont[1]:,}'
    per_item = 0.0
    for p in ref['phases']:
        if p['phase'] == phase: per_item = p['seconds'] / max(1, p['items'])
    lost = r.get('since_step_s', 0.0) + redo * per_item
    kills.append({'run': r['run'], 'kind': r['kind'], 'seconds': r['seconds'], 'phase': phase,
                  'items': items, 'cont': cont, 'redo': redo, 'note': note, 'lost': lost})

per = {}
for k in kills: per.setdefault(k['phase'], []).append(k)
# The engine's default --unit-points (the soak's runs use the default).
U = int(os.environ.get('UNIT_POINTS', '4194304'))
one_unit = {'import': f'{U:,} points', 'bsp': f'{U:,} points written (out of core; x G/8 '
            'with G > 8 partition files), a group of streamed splits (<= 3 passes); the build '
            '(in core)', 'layout': f'{max(1, U // 65536)} blocks',
            'records': f'~{U / pts_per_patch:.0f} patches ({U:,} points)',
            'filter': f'~{U / pts_per_patch:.0f} patches ({U:,} points)'}
rows = ["| phase | kills | of them compound | max redo | median redo | max redo (points) | "
        "one unit | lost, max / median (s, est.) |", "|---|---:|---:|---:|---:|---:|---|---:|"]
for ph in order:
    ks = per.get(ph, [])
    if not ks:
        rows.append(f"| {ph} | 0 | 0 | | | | {one_unit.get(ph, '')} | |"); continue
    redos = [k['redo'] for k in ks]
    lost = [k['lost'] for k in ks]
    lost_s = f"{max(lost):.2f} / {statistics.median(lost):.2f}"
    comp = sum(1 for k in ks if k['kind'] == 'compound')
    if ph == 'startup':
        rows.append(f"| startup (before any phase) | {len(ks)} | {comp} | 0 | 0 | 0 | | "
                    f"{lost_s} |"); continue
    mx, md = max(redos), statistics.median(redos)
    rows.append(f"| {ph} | {len(ks)} | {comp} | {mx:,} {unit[ph]} | {md:,.0f} {unit[ph]} | "
                f"{as_points(ph, mx):,.0f} | {one_unit[ph]} | {lost_s} |")
per_table = "\n".join(rows)
restarts = [k for k in kills if k['note']]
run_s = sum(r['seconds'] for r in runs)
lost_all = sum(k['lost'] for k in kills)
out_sha, ref_sha = rd(tag + '.out.sha'), rd(tag + '.ref.sha')
yn = lambda b: 'yes' if b else '**NO**'
summary = "\n".join([
    "| | |", "|---|---|",
    f"| points | {points:,} (output {int(rd(tag + '.out.count') or 0):,}, reference "
    f"{int(rd(tag + '.ref.count')):,}: {'equal' if count_ok else '**DIFFERENT**'}) |",
    f"| kills delivered | {len(kills)} of {soak['kills_asked']} asked |",
    f"| compound kills | {sum(1 for k in kills if k['kind'] == 'compound')} |",
    *([] if os.environ.get('SIGNAL', 'KILL') == 'KILL' else [
        f"| signal | SIG{os.environ['SIGNAL']} |",
        f"| exit after the signal | max {max((r.get('exit_s', 0) for r in soak['runs'] if r.get('killed')), default=0):.2f} s; "
        f"exit codes {dict(sorted(collections.Counter(str(r.get('rc')) for r in soak['runs'] if r.get('killed')).items()))}; "
        f"hung {sum(1 for r in soak['runs'] if r.get('hung'))} |"]),
    f"| runs | {len(runs)} (soak status: {soak['status']}) |",
    f"| soak wall time | {soak['soak_seconds']:.1f} s ({run_s:.1f} s in the runs) against "
    f"{ref_s:.1f} s uninterrupted ({soak['soak_seconds'] / ref_s:.2f}x) |",
    f"| phase restarted by a kill | {len(restarts)} |",
    f"| work lost to the kills (s, est.) | {lost_all:.1f} |",
    f"| the rest: restarts (process start, resume checks, phase setup) | "
    f"{soak['soak_seconds'] - ref_s - lost_all:.1f} s over {len(runs) - 1} restarts |",
    f"| sha256 equal to the uninterrupted run | {yn(sha_ok)} ({out_sha[:16]}…) |",
    f"| `specstream verify JOB` clean | {yn(verify_ok)} |"])
print(summary); print(); print(per_table)
for k in restarts: print(f"   kill in run {k['run']} ({k['phase']} {k['items']:,}): {k['note']}")
if not verify_ok and os.path.exists(tag + '.verify.txt'): print(rd(tag + '.verify.txt'))

kill_rows = ["| kill | run | kind | after | killed in | finished at the kill | next run continued "
             "from | redone | lost (s, est.) |", "|---:|---:|---|---:|---|---:|---:|---:|---:|"]
for i, k in enumerate(kills, 1):
    cont = f"{k['cont'][0]} {k['cont'][1]:,}" if k['cont'] else ''
    redone = f"{k['redo']:,}" + (f" ({k['note']})" if k['note'] else '')
    kill_rows.append(f"| {i} | {k['run']} | {k['kind']} | {k['seconds']:.2f} s | {k['phase']} | "
                     f"{k['items']:,} {unit[k['phase']]} | {cont} | "
                     f"{redone} | "
                     f"{k['lost']:.2f} |")
load = lambda f: rd(f).split('load average:')[1].strip()
ref_phases = ", ".join(f"{p['phase']} {p['seconds']:.1f} s ({p['items']:,} {unit[p['phase']]})"
                       for p in ref['phases'] if not p['skipped'])
alloc = ", ".join(f"{n} {c}" for n, c in soak['alloc'].items())
doc = ["# Crash soak (issue 6, reliability plan R1)" if os.environ.get('SIGNAL', 'KILL') == 'KILL'
       else f"# Signal soak (issue 6, reliability plan R13): SIG{os.environ['SIGNAL']} at random moments", "",
       f"Measured {datetime.date.today()}, {os.cpu_count()} cores (`nproc`), load average "
       f"{load(tag + '.load-ref.txt')} before the uninterrupted run and "
       f"{load(tag + '.load-soak.txt')} before the soak. {points:,} generated points "
       "(`specstream generate --shape bumpy-torus --points "
       f"{size} --noise 0.001 --seed 1`), `specstream -q run IN OUT.ply --job JOB --memory "
       f"{memory}`: once uninterrupted ({ref_s:.1f} s: {ref_phases}), then SIGKILLed "
       f"{soak['kills_asked']} times with the same command run again after every kill until "
       "the job completed.", "",
       f"Reproduce: `SEED={soak['seed']} MEMORY={memory} "
       f"{'' if os.environ.get('SIGNAL', 'KILL') == 'KILL' else 'SIGNAL=' + os.environ['SIGNAL'] + ' '}"
       f"scripts/crash-soak.sh {size} "
       f"{soak['kills_asked']}`.", "",
       "Kill schedule: the phases' seconds in the uninterrupted run's report, laid end to "
       "end, make a reference timeline. The plain kills (all but a quarter) get target "
       "moments on it, a share per phase proportional to its seconds with at least one each "
       f"(here: {alloc}), one drawn uniformly in each equal stratum of the phase. Each run is "
       "killed once its engine has logged where it continues (after its resume checks) and "
       "has then run for (target - where it continued) x the wall/reference speed ratio "
       "measured on earlier kills (in the target's phase when it has one: a resumed phase "
       "repeats its setup); a target already passed is replaced by a draw uniform over "
       "(0, remaining timeline / (plain kills left + 1)). A "
       "quarter of the resumes, chosen at random, are compound kills instead: SIGKILL "
       "uniformly 0.2-1 s after the process started (its startup and resume checks).", "",
       "'Finished at the kill' is the newest item the engine had finished (SPECSTREAM_TRACE); "
       "'continued from' is where the next run that got as far continued "
       "(SPECSTREAM_RESUME_LOG, a run report's `resumed_from`); the redo is their difference. "
       "A kill in a phase the next run no longer runs (it had completed) costs 0. The BSP's "
       "trace advances only at its passes and checkpoints, so its redo in items is mostly 0: "
       "the work it loses shows in 'lost', the wall time since the newest finished item at the "
       "kill (the whole run if none; the monitor polls the trace every 10 ms) plus the redo "
       "x the reference's seconds per item. Units: "
       "import points; bsp points handled (a point read by a pass or emitted; a BSP built in "
       f"core is one unit); layout BSP blocks (65,536 points; one unit is {max(1, U // 65536)} "
       f"blocks); records and filter patches (about {pts_per_patch:.0f} points each; a unit "
       f"ends at the first patch crossing a multiple of {U:,} points).", "",
       summary, "", per_table, "",
       "<details><summary>Every kill</summary>", "", "\n".join(kill_rows), "", "</details>", ""]
os.makedirs(os.path.dirname(doc_path) or '.', exist_ok=True)
open(doc_path, "w").write("\n".join(doc))
print(f"== wrote {doc_path}")
PY
[ "$soak_rc" = 0 ] && [ "$sha_ok" = 1 ] && [ "$verify_ok" = 1 ] && [ "$count_ok" = 1 ]

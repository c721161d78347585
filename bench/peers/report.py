#!/usr/bin/python3
"""Tables of the peer benchmark (scripts/bench-peers.sh) from the results in its scratch
directory: one table per task and size, the parameter searches, the load of the machine, and
the list of columns on which a peer beats specstream. Writes docs/benchmarks/peers.md from the
template bench/peers/peers.md.in.

  report.py WORK_DIR OUT.md NOISE BLUR K
"""
import datetime
import glob
import json
import os
import platform
import re
import subprocess
import sys

work, out_md, noise, blur, k = sys.argv[1:6]
here = os.path.dirname(os.path.abspath(__file__))


def load(p):
    with open(p) as f:
        return json.load(f)


def kv_of(path):
    toks = open(path).read().split()
    return dict(zip(toks[::2], toks[1::2]))


def measure(p, tag):
    """Wall, memory, algorithm seconds and errors of one run (p = SIZE-SHAPE prefix). A
    filter-then-subsample chain (ss-fsubP) carries the best-width filter's time and memory."""
    wall, kib = open(f"{work}/{p}-{tag}.time").read().split()[:2]
    wall, kib = float(wall), int(kib)
    t = load(f"{work}/{p}-{tag}-truth.json")["truth"]
    if tag.startswith("ss-"):
        sec = load(f"{work}/{p}-{tag}.json")["seconds"]
        alg = sec["total"] - sec.get("read", 0) - sec.get("write", 0)
    else:
        kv = kv_of(f"{work}/{p}-{tag}.out")
        alg = float(kv["seconds"]) + float(kv.get("normal_seconds", 0))
    if tag.startswith("ss-fsub"):
        fw, fk = open(f"{work}/{p}-ss-gaussian-best.time").read().split()[:2]
        wall, kib = wall + float(fw), max(kib, int(fk))
        sec = load(f"{work}/{p}-ss-gaussian-best.json")["seconds"]
        alg += sec["total"] - sec.get("read", 0) - sec.get("write", 0)
    d, a = t["distance"], t.get("normal_angle_deg") or {}
    flipped = (100.0 * a["flipped"] / a["count"]) if a.get("count") else None
    return {"wall": wall, "mem": kib / 1024, "alg": alg, "count": d["count"],
            "rms": d["rms"], "rms_rel": d["rms_rel"], "max": d["max"],
            "nrms": a.get("rms"), "nmax": a.get("max"), "nmed": a.get("median"),
            "nflip": flipped}


def normal_text(m):
    """Median and RMS angle to the true normal, and the share pointing away from it (> 90°):
    the RMS alone is ruled by the few flipped normals."""
    if m["nrms"] is None:
        return "- (none written)"
    return f"{m['nmed']:.2f}° / {m['nrms']:.2f}° / {m['nflip']:.2f}%"


def ratio(a, b):
    return f"{a / b:.2f}" if b > 0 else "-"


HEAD = ("| size | surface | method | points | wall s | algorithm s | peak MiB | RMS to truth "
        "(of diagonal) | max to truth | normal error median / RMS / flipped | specstream:peer time (alg / "
        "wall) | specstream:peer RMS (subsampling: plain / filtered chain) |\n"
        "|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|")

rows_files = sorted(glob.glob(f"{work}/*-rows.tsv"), key=lambda f: int(os.path.basename(f).split("-")[0]))
tables = {"smooth": [HEAD], "sub10": [HEAD], "sub5": [HEAD]}
short, loads, sweeps, ss_sweeps, params = [], [], [], [], []
sizes = []
for rf in rows_files:
    n = int(os.path.basename(rf).split("-")[0])
    sizes.append(n)
    rows = [line.rstrip("\n").split("\t") for line in open(rf) if line.strip()]
    try:
        loads.append(f"- {n:,} points: load at start `{open(f'{work}/{n}-uptime-start.txt').read().strip()}`; "
                     f"at end `{open(f'{work}/{n}-uptime-end.txt').read().strip()}`")
    except OSError:
        pass
    shapes = []
    for shape, _, _, _ in rows:
        if shape not in shapes:
            shapes.append(shape)
    for shape in shapes:
        p = f"{n}-{shape}"
        try:  # a surface whose run has not finished is left out
            measure_all = [measure(p, r[2]) for r in rows if r[0] == shape]
        except (OSError, KeyError, ValueError) as e:
            print(f"report.py: {p} left out (incomplete: {e})", file=sys.stderr)
            continue
        inp = load(f"{work}/{p}-input-truth.json")["truth"]
        d, a = inp["distance"], inp["normal_angle_deg"]
        tables["smooth"].append(
            f"| {n/1e6:g} M | {shape} | *noisy input* (estimated normals) | {d['count']:,} | | | | "
            f"{d['rms']:.3g} ({d['rms_rel']*100:.3f}%) | {d['max']:.3g} | "
            f"{a['median']:.2f}° / {a['rms']:.2f}° / {100.0 * a['flipped'] / a['count']:.2f}% | | |")
        for task in ("smooth", "sub10", "sub5"):
            trows = [r for r in rows if r[0] == shape and r[1] == task]
            if not trows:
                continue
            # Peers are set against specstream's best filter width when it was swept (as PCL's
            # radius is), else against its default.
            ref_tag = f"ss-{task}"
            if task == "smooth":
                # The best of specstream's swept smoothers (gaussian width, Wiener noise level).
                cands = [r[2] for r in trows if r[2] in ("ss-gaussian-best", "ss-wiener-d-best",
                                                         "ss-wiener-r-best")] or ["ss-gaussian"]
                ref_tag = min(cands, key=lambda t: measure(p, t)["rms"])
            ref = measure(p, ref_tag)
            # Subsampling peers are also set against the filter-then-subsample chain: WLOP
            # denoises as it subsamples, the plain spectral subsampler does not.
            chain = (measure(p, f"ss-f{task}")
                     if task != "smooth" and any(r[2] == f"ss-f{task}" for r in trows) else None)
            for _, _, tag, label in trows:
                m = measure(p, tag)
                if tag == ref_tag and task == "smooth":
                    label += " **(reference)**"
                if tag.startswith("ss-"):
                    rt, rr = "", ""
                else:
                    rt = f"{ratio(ref['alg'], m['alg'])} / {ratio(ref['wall'], m['wall'])}"
                    rr = ratio(ref["rms"], m["rms"])
                    if chain:
                        rr += f" / {ratio(chain['rms'], m['rms'])}"
                normal = normal_text(m)
                if m["nrms"] is not None and task != "smooth" and not tag.startswith("ss-"):
                    normal += " (averaged)" if "voxel" in tag else " (kept)"
                tables[task].append(
                    f"| {n/1e6:g} M | {shape} | {label} | {m['count']:,} | {m['wall']:.1f} | "
                    f"{m['alg']:.2f} | {m['mem']:.0f} | {m['rms']:.3g} ({m['rms_rel']*100:.3f}%) | "
                    f"{m['max']:.3g} | {normal} | {rt} | {rr} |")
                if tag.startswith("ss-"):
                    continue
                worse = []
                if m["alg"] < ref["alg"]:
                    worse.append(f"algorithm time {ref['alg']:.2f} s vs {m['alg']:.2f} s")
                if m["mem"] < ref["mem"]:
                    worse.append(f"peak memory {ref['mem']:.0f} vs {m['mem']:.0f} MiB")
                if m["rms"] < ref["rms"]:
                    worse.append(f"RMS {ref['rms']:.3g} vs {m['rms']:.3g}")
                if m["max"] < ref["max"]:
                    worse.append(f"max {ref['max']:.3g} vs {m['max']:.3g}")
                if m["nmed"] is not None and ref["nmed"] is not None and m["nmed"] < ref["nmed"]:
                    worse.append(f"normal median {ref['nmed']:.2f}° vs {m['nmed']:.2f}°")
                if worse:
                    short.append(f"- {n/1e6:g} M {shape}, {task}, against {label}: " +
                                 "; ".join(worse) + ".")
        # Parameter searches of this surface and size.
        for _, task, tag, label in rows:
            if shape != _ or not re.search(r"grid|hierarchy|voxel-", tag):
                continue
            kv = kv_of(f"{work}/{p}-{tag}.out")
            extra = f", {float(kv['leaf_spacings']):.2f} mean spacings" if "leaf_spacings" in kv else ""
            params.append(f"- {n/1e6:g} M {shape} {task} {label}: parameter {float(kv['param']):.6g}"
                          f"{extra} after {kv['probes']} probes ({kv['search_seconds']} s of search)")
        for mode, what in (("d", "denoising, blur=0"), ("r", "restoring the known blur")):
            wf = f"{work}/{shape}-wiener-{mode}-sweep.tsv"
            if n > 1000000 or not os.path.exists(wf):
                continue
            best = open(f"{work}/{shape}-wiener-{mode}-best.txt").read().strip()
            lines = [f"| {shape} | Wiener noise ({what}) | wall s | algorithm s | RMS to truth | "
                     "max to truth | normal median / RMS |", "|---|---:|---:|---:|---:|---:|---:|"]
            for kk, _rms in (l.split("\t") for l in open(wf) if l.strip()):
                m = measure(p, f"ss-wiener-{mode}-k{kk}")
                mark = " **(chosen)**" if kk == best else ""
                lines.append(f"| {n/1e6:g} M | {kk}σ{mark} | {m['wall']:.1f} | {m['alg']:.2f} | "
                             f"{m['rms']:.3g} | {m['max']:.3g} | {m['nmed']:.2f}° / {m['nrms']:.2f}° |")
            ss_sweeps.append("\n".join(lines))
        ss_sweep = f"{work}/{shape}-ss-sweep.tsv"
        if n <= 1000000 and os.path.exists(ss_sweep):
            best = open(f"{work}/{shape}-ss-best.txt").read().strip()
            lines = [f"| {shape} | gaussian wavelength | wall s | algorithm s | RMS to truth | "
                     "max to truth | normal median / RMS |", "|---|---:|---:|---:|---:|---:|---:|"]
            for w, _rms in (l.split("\t") for l in open(ss_sweep) if l.strip()):
                m = measure(p, "ss-gaussian" if w == "4s" else f"ss-gaussian-w{w}")
                mark = " **(chosen)**" if w == best else ""
                lines.append(f"| {n/1e6:g} M | {w}{mark} | {m['wall']:.1f} | {m['alg']:.2f} | "
                             f"{m['rms']:.3g} | {m['max']:.3g} | {m['nmed']:.2f}° / {m['nrms']:.2f}° |")
            ss_sweeps.append("\n".join(lines))
        sweep_file = f"{work}/{shape}-mls-sweep.tsv"
        if n <= 1000000 and os.path.exists(sweep_file):
            best = open(f"{work}/{shape}-mls-best.txt").read().strip()
            lines = [f"| {shape} | radius (mean spacings) | radius (model units) | wall s | "
                     "algorithm s | RMS to truth | max to truth | normal median / RMS |",
                     "|---|---:|---:|---:|---:|---:|---:|---:|"]
            for r, _rms in (l.split("\t") for l in open(sweep_file) if l.strip()):
                m = measure(p, f"pcl-mls-r{r}")
                kv = kv_of(f"{work}/{p}-pcl-mls-r{r}.out")
                mark = " **(chosen)**" if r == best else ""
                lines.append(f"| {n/1e6:g} M | {r}{mark} | {float(kv['radius']):.4g} | {m['wall']:.1f} | "
                             f"{m['alg']:.2f} | {m['rms']:.3g} | {m['max']:.3g} | {m['nmed']:.2f}° / {m['nrms']:.2f}° |")
            kv = kv_of(f"{work}/{p}-pcl-mls-r{best}.out")
            sweeps.append(f"Mean spacing s = {float(kv['spacing']):.4g} (mean nearest-neighbour "
                          f"distance {float(kv['nn_mean']):.4g}).\n\n" + "\n".join(lines))

cpu = "unknown"
for line in open("/proc/cpuinfo"):
    if line.startswith("model name"):
        cpu = line.split(":", 1)[1].strip()
        break


def version(pkg):
    try:
        return subprocess.run(["dpkg-query", "-W", "-f=${Version}", pkg], capture_output=True,
                              text=True).stdout or "?"
    except OSError:
        return "?"


machine = (f"{datetime.date.today()}, {cpu}, {os.cpu_count()} cores, "
           f"{platform.system()} {platform.release()}; CGAL {version('libcgal-dev')}, "
           f"PCL {version('libpcl-dev')}, Open3D {version('python3-open3d')}")
fields = {
    "machine": machine,
    "sizes": ", ".join(f"{s:,}" for s in sizes),
    "noise": noise, "blur": blur, "k": k,
    "smooth": "\n".join(tables["smooth"]),
    "sub10": "\n".join(tables["sub10"]),
    "sub5": "\n".join(tables["sub5"]),
    "sweeps": "\n\n".join(sweeps) if sweeps else "(no sweep in this run)",
    "ss_sweeps": "\n\n".join(ss_sweeps) if ss_sweeps else "(no sweep in this run)",
    "params": "\n".join(params),
    "loads": "\n".join(loads),
    "short": "\n".join(short) if short else "- nowhere in this run.",
}
doc = open(f"{here}/peers.md.in").read()
for key, val in fields.items():
    doc = doc.replace("@" + key + "@", str(val))
open(out_md, "w").write(doc)
print(fields["smooth"] + "\n\n" + fields["sub10"] + "\n\n" + fields["sub5"] + "\n\n" +
      fields["sweeps"] + "\n\n" + fields["ss_sweeps"] + "\n\n" + fields["params"] + "\n\n" + fields["loads"] + "\n\n" +
      fields["short"])

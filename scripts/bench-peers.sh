#!/usr/bin/env bash
# Peer benchmark: specstream smoothing and subsampling against CGAL (jet and bilateral smoothing,
# grid, hierarchy and WLOP simplification), PCL (moving-least-squares smoothing, voxel grid) and
# Open3D (voxel and uniform down-sampling) on noisy generated scans with known truth (bumpy
# torus, terrain, a blurred bumpy torus), measured against the true surface. Writes the tables
# to docs/benchmarks/peers.md.
#   scripts/bench-peers.sh [POINTS...]        (default: 1000000)
# Environment:
#   BUILD_DIR       specstream build (default build)
#   PEER_BUILD_DIR  build of bench/peers, a separate CMake project (default /tmp/build-peers)
#   BENCH_DIR       scratch directory (default /tmp/specstream-peers)
#   PEERS_SHAPES    surfaces (default "bumpy-torus terrain bumpy-torus-blur")
#   PEERS_SKIP      method tags not to run at sizes above 1M, e.g. "cgal-bilateral cgal-hierarchy"
#   MLS_SWEEP       PCL MLS search radii in mean spacings, swept at sizes up to 1M (default
#                   "2 3 4 6 8 12 16 24 32"); larger sizes reuse the best multiple found for that
#                   surface, capped at MLS_CAP spacings when set (the cost grows as r^2)
#   SS_SWEEP        specstream gaussian wavelengths swept besides the default 4s, at sizes up to
#                   1M (default "6s 8s 12s 16s 24s 32s"); larger sizes reuse the best one
#   WIENER_SWEEP    specstream Wiener noise levels in multiples of the generator's noise sigma,
#                   swept at sizes up to 1M (default "1 1.5 2 3 4 6 8"), for denoising (blur=0) and,
#                   on the blurred surface, restoring the known blur; larger sizes reuse the best
#   The sweeps go up their list and stop at the first setting whose RMS distance to the truth
#   is worse than the best so far (the error is unimodal in the width: less noise, more bias).
#   A step whose TAG.time is already in BENCH_DIR is not run again, so an interrupted or
#   extended run picks up where it was (remove BENCH_DIR, or the step's files, to redo it).
#   PEERS_FIX_SIGNS=0    keep the signs `specstream normals --keep-orientation` gives
#   PEERS_REPORT_ONLY=1  rewrite the tables from the results already in BENCH_DIR
set -euo pipefail
cd "$(dirname "$0")/.."
root=$PWD
build=${BUILD_DIR:-build}
peer_build=${PEER_BUILD_DIR:-/tmp/build-peers}
work=${BENCH_DIR:-/tmp/specstream-peers}
sizes=("$@"); [ ${#sizes[@]} -eq 0 ] && sizes=(1000000)
shapes=${PEERS_SHAPES:-"bumpy-torus terrain bumpy-torus-blur"}
skip=" ${PEERS_SKIP:-} "
mls_sweep=${MLS_SWEEP:-"2 3 4 6 8 12 16 24 32"}
wiener_sweep=${WIENER_SWEEP:-"1 1.5 2 3 4 6 8"}
ss_sweep=${SS_SWEEP:-"6s 8s 12s 16s 24s 32s"}
noise=0.002
blur=0.01
k=24
mkdir -p "$work"

if [ -z "${PEERS_REPORT_ONLY:-}" ]; then
  # Peers from Debian: header-only CGAL (Eigen for the jet fits, TBB for the parallel tag), PCL,
  # Open3D's Python module (run with Debian's /usr/bin/python3).
  missing=()
  for pkg in libcgal-dev libeigen3-dev libtbb-dev libpcl-dev python3-open3d; do
    dpkg -s "$pkg" >/dev/null 2>&1 || missing+=("$pkg")
  done
  if [ ${#missing[@]} -gt 0 ]; then
    sudo_cmd=""; [ "$(id -u)" -ne 0 ] && sudo_cmd=sudo
    DEBIAN_FRONTEND=noninteractive $sudo_cmd apt-get install -y --no-install-recommends \
      "${missing[@]}"
  fi
  if [ ! -x "$build/bin/specstream" ]; then
    cmake -S . -B "$build" -DCMAKE_BUILD_TYPE=Release >/dev/null
    cmake --build "$build" -j"$(nproc)" --target specstream_cli
  fi
  cmake -S bench/peers -B "$peer_build" -DCMAKE_BUILD_TYPE=Release >/dev/null
  cmake --build "$peer_build" -j"$(nproc)" --target cgal_peer pcl_peer >/dev/null
fi
ss=$root/$build/bin/specstream
cgal=$peer_build/cgal_peer
pcl=$peer_build/pcl_peer
o3d="/usr/bin/python3 $root/bench/peers/open3d_peer.py"

# timed TAG CMD...: wall seconds and peak RSS (KiB) of the whole process into TAG.time, its
# stdout into TAG.out.
timed() {
  local tag=$1; shift
  if [ -f "$work/$tag.time" ] && [ "$(wc -w < "$work/$tag.time")" -ge 2 ]; then
    echo "  $(date +%T) $tag (done before)" >&2
    return
  fi
  echo "  $(date +%T) $tag" >&2
  /usr/bin/time -f "%e %M" -o "$work/$tag.time.tmp" "$@" > "$work/$tag.out"
  mv "$work/$tag.time.tmp" "$work/$tag.time"
}
# truth TAG: distances of TAG.ply to the generated surface, into TAG-truth.json (once).
truth() {
  [ "$work/$1-truth.json" -nt "$work/$1.ply" ] && return
  $ss -q compare "$work/$1.ply" --truth "$gen" --json > "$work/$1-truth.json"
}
# skipped N TAG: true when TAG is listed in PEERS_SKIP and N is above 1M, unless this surface's
# run of it is already in BENCH_DIR (then its row stays in the tables).
skipped() {
  [ "$1" -gt 1000000 ] && [[ "$skip" == *" $2 "* ]] && ! ls "$work/$p-$2"*.time >/dev/null 2>&1
}
rms_of() { python3 -c "import json; print(json.load(open('$1'))['truth']['distance']['rms'])"; }
count_of() { python3 -c "import json; print(json.load(open('$1'))['points_out'])"; }
# worse A B: true when the number A is above B.
worse() { python3 -c "import sys; sys.exit(0 if float('$1') > float('$2') else 1)"; }
# swept TAG SETTING FILE: one step of a sweep. Measures TAG against the truth and appends
# "SETTING rms" to FILE; false once the sweep has passed its best (the rms is above best_rms,
# the best so far, which it updates otherwise).
swept() {
  truth "$p-$1"
  local r; r=$(rms_of "$work/$p-$1-truth.json")
  printf '%s	%s
' "$2" "$r" >> "$3"
  worse "$r" "$best_rms" && return 1
  best_rms=$r
}
# best_of FILE: the setting of a sweep file's lowest rms.
best_of() { sort -t$'\t' -k2,2g "$1" | head -1 | cut -f1; }

for n in "${sizes[@]}"; do
  [ -n "${PEERS_REPORT_ONLY:-}" ] && break
  uptime > "$work/$n-uptime-start.txt"
  : > "$work/$n-rows.tsv"
  row() { printf '%s\t%s\t%s\t%s\n' "$1" "$2" "$3" "$4" >> "$work/$n-rows.tsv"; }  # shape task tag label
  for shape in $shapes; do
    p=$n-$shape
    gen="$work/$p-generated.ply"
    in="$work/$p-input.ply"
    base=${shape%-blur}
    extra=""; [ "$shape" != "$base" ] && extra="--blur $blur"
    echo "$(date +%T) $p" >&2
    # The generator writes exact normals; every method gets normals estimated from the noisy
    # positions instead (k = 48 plane fits, signed like the exact ones, as a scanner's viewpoint
    # would give), so none is handed the truth. GEN stays the reference of every measurement.
    [ -f "$gen" ] || $ss -q generate --shape "$base" --points "$n" --noise "$noise" $extra \
      --seed 1 --out "$gen"
    [ -f "$in" ] || $ss -q normals "$gen" "$in" --keep-orientation --in-core
    # Until --keep-orientation was honoured with --in-core, the signs came from propagation
    # (0.8% opposite to the exact normals on the 1 M torus, 11% on the 1 M terrain, 51% on the
    # 4 M torus); inputs made then are re-signed here from GEN (PEERS_FIX_SIGNS=0 skips this,
    # as in the first 1 M pass). A newly made input is already signed like GEN.
    if [ "${PEERS_FIX_SIGNS:-1}" != 0 ] && [ ! -f "$in.signed" ]; then
      /usr/bin/python3 "$root/bench/peers/orient_like.py" "$in" "$gen" > "$in.signed"
    fi
    $ss -q compare "$in" --truth "$gen" --json > "$work/$p-input-truth.json"
    tags=()
    # --- Smoothing ---
    timed "$p-ss-gaussian" $ss -q filter "$in" "$work/$p-ss-gaussian.ply" --filter gaussian \
      --report "$work/$p-ss-gaussian.json"
    row "$shape" smooth ss-gaussian "specstream filter gaussian"; tags+=(ss-gaussian)
    # specstream's filter width, swept like PCL's radius (the default 4s plus SS_SWEEP); the
    # best RMS distance to the truth is the row the peers are set against.
    if [ "$n" -le 1000000 ] || [ ! -f "$work/$shape-ss-best.txt" ]; then
      truth "$p-ss-gaussian"
      best_rms=$(rms_of "$work/$p-ss-gaussian-truth.json")
      printf '4s\t%s\n' "$best_rms" > "$work/$shape-ss-sweep.tsv"
      for w in $ss_sweep; do
        timed "$p-ss-gaussian-w$w" $ss -q filter "$in" "$work/$p-ss-gaussian-w$w.ply" \
          --filter "gaussian:wavelength=$w" --report "$work/$p-ss-gaussian-w$w.json"
        swept "ss-gaussian-w$w" "$w" "$work/$shape-ss-sweep.tsv" || break
      done
      best=$(best_of "$work/$shape-ss-sweep.tsv")
      src=ss-gaussian; [ "$best" != 4s ] && src=ss-gaussian-w$best
      for f in ply out time json; do cp "$work/$p-$src.$f" "$work/$p-ss-gaussian-best.$f"; done
      echo "$best" > "$work/$shape-ss-best.txt"
    else
      best=$(cat "$work/$shape-ss-best.txt")
      timed "$p-ss-gaussian-best" $ss -q filter "$in" "$work/$p-ss-gaussian-best.ply" \
        --filter "gaussian:wavelength=$best" --report "$work/$p-ss-gaussian-best.json"
    fi
    row "$shape" smooth ss-gaussian-best "specstream filter gaussian:wavelength=$best (best of sweep)"
    tags+=(ss-gaussian-best)
    # Wiener: the generator's noise sigma (model units = NOISE x diagonal) known, as the blur
    # is; noise=auto reads the noise floor off each patch's highest frequencies, where the
    # scattered-data approximation has damped it, and the default row shows what that gives.
    # The level is swept in multiples of sigma like the widths (the white-noise model of the
    # filter does not see that the approximation also colours the noise, docs/benchmarks/peers.md).
    diag=$(python3 -c "import json; d=json.load(open('$work/$p-input-truth.json'))['truth']['distance']; print('%.9g' % (d['rms'] / d['rms_rel']))")
    nsig=$(python3 -c "print('%.6g' % ($noise * $diag))")
    bsig=$(python3 -c "print('%.6g' % ($blur * $diag))")
    modes="d"; [ "$shape" != "$base" ] && modes="d r"
    for mode in $modes; do
      bl=0; what="denoising, blur=0"
      [ "$mode" = r ] && { bl=$bsig; what="restoring the known blur"; }
      if [ "$mode" = r ]; then
        timed "$p-ss-wiener" $ss -q filter "$in" "$work/$p-ss-wiener.ply" \
          --filter "wiener:blur=$bsig" --report "$work/$p-ss-wiener.json"
        row "$shape" smooth ss-wiener "specstream filter wiener:blur=$bsig (known blur, noise=auto)"
        tags+=(ss-wiener)
      fi
      if [ "$n" -le 1000000 ] || [ ! -f "$work/$shape-wiener-$mode-best.txt" ]; then
        : > "$work/$shape-wiener-$mode-sweep.tsv"
        best_rms=1e300
        for km in $wiener_sweep; do  # (not k: that is CGAL's neighbour count)
          t=ss-wiener-$mode-k$km
          timed "$p-$t" $ss -q filter "$in" "$work/$p-$t.ply" \
            --filter "wiener:blur=$bl,noise=$(python3 -c "print('%.6g' % ($km * $nsig))")" \
            --report "$work/$p-$t.json"
          swept "$t" "$km" "$work/$shape-wiener-$mode-sweep.tsv" || break
        done
        best=$(best_of "$work/$shape-wiener-$mode-sweep.tsv")
        for f in ply out time json; do
          cp "$work/$p-ss-wiener-$mode-k$best.$f" "$work/$p-ss-wiener-$mode-best.$f"
        done
        echo "$best" > "$work/$shape-wiener-$mode-best.txt"
      else
        best=$(cat "$work/$shape-wiener-$mode-best.txt")
        timed "$p-ss-wiener-$mode-best" $ss -q filter "$in" "$work/$p-ss-wiener-$mode-best.ply" \
          --filter "wiener:blur=$bl,noise=$(python3 -c "print('%.6g' % ($best * $nsig))")" \
          --report "$work/$p-ss-wiener-$mode-best.json"
      fi
      row "$shape" smooth ss-wiener-$mode-best \
        "specstream filter wiener:blur=$bl,noise=${best}σ ($what, best of sweep)"
      tags+=(ss-wiener-$mode-best)
    done
    if ! skipped "$n" cgal-jet; then
      timed "$p-cgal-jet" $cgal jet_smooth "$in" "$work/$p-cgal-jet.ply" --k $k
      row "$shape" smooth cgal-jet "CGAL jet_smooth k=$k + jet normals"; tags+=(cgal-jet)
    fi
    if ! skipped "$n" cgal-bilateral; then
      timed "$p-cgal-bilateral" $cgal bilateral "$in" "$work/$p-cgal-bilateral.ply" --k $k \
        --sharpness 25 --iterations 3
      row "$shape" smooth cgal-bilateral "CGAL bilateral k=$k, 25°, 3 it."; tags+=(cgal-bilateral)
    fi
    if ! skipped "$n" pcl-mls; then
      capped=""
      if [ "$n" -le 1000000 ] || [ ! -f "$work/$shape-mls-best.txt" ]; then
        # Radius sweep in mean spacings; the best RMS distance to the truth is the PCL row.
        : > "$work/$shape-mls-sweep.tsv"
        best_rms=1e300
        for r in $mls_sweep; do
          timed "$p-pcl-mls-r$r" $pcl mls "$in" "$work/$p-pcl-mls-r$r.ply" --radius-spacings "$r"
          swept "pcl-mls-r$r" "$r" "$work/$shape-mls-sweep.tsv" || break
        done
        best=$(best_of "$work/$shape-mls-sweep.tsv")
        for f in ply out time; do cp "$work/$p-pcl-mls-r$best.$f" "$work/$p-pcl-mls.$f"; done
        echo "$best" > "$work/$shape-mls-best.txt"
      else
        best=$(cat "$work/$shape-mls-best.txt" 2>/dev/null || echo 4)
        if [ -n "${MLS_CAP:-}" ] && worse "$best" "$MLS_CAP"; then
          capped=" (capped; best at 1 M: $(cat "$work/$shape-mls-best.txt"))"; best=$MLS_CAP
        fi
        timed "$p-pcl-mls" $pcl mls "$in" "$work/$p-pcl-mls.ply" --radius-spacings "$best"
      fi
      row "$shape" smooth pcl-mls "PCL MLS r=${best}s, order 2${capped:-}"; tags+=(pcl-mls)
    fi
    # --- Subsampling to 10% and 5%, the peers at the count specstream produced ---
    for pct in 10 5; do
      t=sub$pct
      timed "$p-ss-$t" $ss -q subsample "$in" "$work/$p-ss-$t.ply" --target-points $pct% \
        --no-measure --report "$work/$p-ss-$t.json"
      row "$shape" $t ss-$t "specstream subsample $pct%"; tags+=(ss-$t)
      count=$(count_of "$work/$p-ss-$t.json")
      # The denoising chain a user would run: the best-width filter's output, subsampled. Its
      # time in the tables is the filter's plus this run's (report.py adds them).
      timed "$p-ss-f$t" $ss -q subsample "$work/$p-ss-gaussian-best.ply" "$work/$p-ss-f$t.ply" \
        --target-points $pct% --no-measure --report "$work/$p-ss-f$t.json"
      row "$shape" $t ss-f$t "specstream filter gaussian (best width) + subsample $pct%"
      tags+=(ss-f$t)
      timed "$p-cgal-grid-$t" $cgal grid "$in" "$work/$p-cgal-grid-$t.ply" --target "$count"
      row "$shape" $t cgal-grid-$t "CGAL grid_simplify"; tags+=(cgal-grid-$t)
      if ! skipped "$n" cgal-hierarchy; then
        timed "$p-cgal-hierarchy-$t" $cgal hierarchy "$in" "$work/$p-cgal-hierarchy-$t.ply" \
          --target "$count"
        row "$shape" $t cgal-hierarchy-$t "CGAL hierarchy_simplify"; tags+=(cgal-hierarchy-$t)
      fi
      if ! skipped "$n" cgal-wlop; then
        timed "$p-cgal-wlop-$t" $cgal wlop "$in" "$work/$p-cgal-wlop-$t.ply" --target "$count"
        row "$shape" $t cgal-wlop-$t "CGAL wlop_simplify_and_regularize"; tags+=(cgal-wlop-$t)
      fi
      timed "$p-pcl-voxel-$t" $pcl voxel "$in" "$work/$p-pcl-voxel-$t.ply" --target "$count"
      row "$shape" $t pcl-voxel-$t "PCL VoxelGrid"; tags+=(pcl-voxel-$t)
      timed "$p-o3d-voxel-$t" $o3d voxel "$in" "$work/$p-o3d-voxel-$t.ply" --target "$count"
      row "$shape" $t o3d-voxel-$t "Open3D voxel_down_sample"; tags+=(o3d-voxel-$t)
      timed "$p-o3d-uniform-$t" $o3d uniform "$in" "$work/$p-o3d-uniform-$t.ply" \
        --target "$count"
      row "$shape" $t o3d-uniform-$t "Open3D uniform_down_sample"; tags+=(o3d-uniform-$t)
    done
    for m in "${tags[@]}"; do truth "$p-$m"; done
  done
  uptime > "$work/$n-uptime-end.txt"
done

/usr/bin/python3 "$root/bench/peers/report.py" "$work" "$root/docs/benchmarks/peers.md" \
  "$noise" "$blur" "$k"

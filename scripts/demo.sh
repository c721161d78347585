#!/usr/bin/env bash
# The main job on a built-in input: sets up, generates a noisy scan with a known true surface,
# imports it into a point store, denoises it with a spectral filter and measures the result
# against the truth. Outputs go to demo-out/ (or $1).
set -euo pipefail
cd "$(dirname "$0")/.."
out=${1:-demo-out}
scripts/setup.sh build >/dev/null
ss=build/bin/specstream
mkdir -p "$out"
echo "== generate: noisy bumpy torus, 200,000 points, noise 0.2% of the diagonal"
$ss generate --shape bumpy-torus --points 200000 --noise 0.002 --seed 1 --out "$out/noisy.ply"
echo "== import into a chunked point store"
$ss import "$out/noisy.ply" --store "$out/noisy.store" --force
$ss info "$out/noisy.store"
if $ss filter --help >/dev/null 2>&1; then
  echo "== denoise with a Gaussian spectral low-pass"
  $ss filter "$out/noisy.ply" "$out/denoised.ply" --filter gaussian
  echo "== distance to the true surface: input, then output"
  $ss compare "$out/noisy.ply" "$out/noisy.ply"
  $ss compare "$out/denoised.ply" "$out/noisy.ply"
fi
echo "demo outputs in $out/"

#!/usr/bin/env bash
# The main job on a built-in input: sets up, generates a noisy scan whose true surface is known,
# imports it into a chunked point store, denoises it with a spectral Gaussian low-pass (and
# writes a JSON run report), measures input and output against the true surface, subsamples
# the result by Fourier sampling and renders a before/after picture and the patch layout.
# Outputs go to demo-out/ (or $1).
set -euo pipefail
cd "$(dirname "$0")/.."
out=${1:-demo-out}
scripts/setup.sh build >/dev/null
ss=build/bin/specstream
mkdir -p "$out"
echo "== generate: noisy bumpy torus, 200,000 points, noise sigma 0.2% of the diagonal"
$ss generate --shape bumpy-torus --points 200000 --noise 0.002 --seed 1 --out "$out/noisy.ply"
echo "== import into a chunked, compressed, checksummed point store"
$ss import "$out/noisy.ply" --store "$out/noisy.store" --force
$ss info "$out/noisy.store"
echo "== denoise: spectral Gaussian low-pass (patch layout, SDA, FFT, filter, blending)"
$ss filter "$out/noisy.store" "$out/denoised.ply" --filter gaussian --report "$out/report.json"
echo "== distance to the true surface: the noisy input"
$ss compare "$out/noisy.ply" "$out/noisy.ply" | grep -E "true surface|distance|exact normals"
echo "== distance to the true surface: the denoised output"
$ss compare "$out/denoised.ply" "$out/noisy.ply" | grep -E "true surface|distance|exact normals"
echo "== subsample the denoised scan, keeping 98% of each patch's signal power"
$ss subsample "$out/denoised.ply" "$out/subsampled.ply" --keep-power 98% --report "$out/subsample.json"
echo "== pictures: before/after pair, and the patch layout"
$ss render "$out/noisy.ply" "$out/before-after.png" --compare "$out/denoised.ply" --width 1200 --height 500
$ss render "$out/noisy.ply" "$out/patches.png" --color patch
echo
echo "outputs in $out/:"
echo "  noisy.ply (input), noisy.store (its point store), denoised.ply, report.json,"
echo "  subsampled.ply, subsample.json, before-after.png, patches.png"

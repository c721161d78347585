#!/bin/sh
# Regenerates the pictures of docs/user-guide.md from generated data (deterministic: same
# binary, same bytes). Usage: docs/images/make-images.sh [path/to/specstream]
set -eu
S=${1:-specstream}
OUT=$(cd "$(dirname "$0")" && pwd)
WORK=$(mktemp -d)
trap 'rm -rf "$WORK"' EXIT
cd "$WORK"
q() { "$S" --quiet "$@"; }
q generate --shape bumpy-torus --points 200000 --noise 0.002 --seed 1 --out noisy.ply
q filter noisy.ply smooth.ply --filter gaussian
q render noisy.ply "$OUT/denoise-before-after.png" --compare smooth.ply --width 900 --height 400
q generate --shape bumpy-torus --points 200000 --seed 1 --out clean.ply
q filter clean.ply flattened.ply --filter 'gaussian:wavelength=40s'
q render flattened.ply "$OUT/displacement.png" --color displacement --reference clean.ply \
  --width 800 --height 560
q generate --shape flat-curved --points 200000 --seed 1 --out flat-curved.ply
q render flat-curved.ply "$OUT/patch-layout.png" --color patch --max-aperture 30 \
  --max-patch-points 20000 --normals stored --width 800 --height 560
q subsample flat-curved.ply adaptive.ply --target-points 25%
q render adaptive.ply "$OUT/density.png" --color density --width 800 --height 560
q spectrum noisy.ply "$OUT/spectrum.png" --patch 10 --size 560 > /dev/null
q spectrum noisy.ply "$OUT/spectrum-average.png" --average --size 450 > /dev/null
ls -l "$OUT"/*.png

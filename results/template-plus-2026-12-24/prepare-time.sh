#!/usr/bin/env bash
# `rayemb prepare` of the example CT at 256 px with the default encoder: the templates embedded
# with the weights' 3 x 3 ensemble (default), with a plus of five (plus.json) and with none,
# alternating, twice each, nothing else running; wall seconds and peak memory.
# Usage: results/template-plus-2026-12-24/prepare-time.sh > prepare-time.txt
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
cd "$here/../.."
shared="${SHARED:-../shared}"
bin="${BIN:-target/release/rayemb}"
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
echo '{"template_ensemble": {"step": 0, "radius": 0}}' > "$tmp/none.json"
lscpu | grep -m1 "Model name"; grep -m1 "model\s" /proc/cpuinfo
for round in 1 2; do
  for c in default plus none; do
    cfg=()
    [ $c = plus ] && cfg=(--config "$here/plus.json")
    [ $c = none ] && cfg=(--config "$tmp/none.json")
    /usr/bin/time -f "$c round $round: %e s, %M kB peak" "$bin" prepare --ct "$shared/data/cxr.nii.gz" \
      --mask "$shared/data/mask.nii.gz" --xray "$shared/eval-dev/case000/image.npy" --sdd 1020 \
      --pixel-spacing 1.171875 "${cfg[@]}" --out "$tmp/$c.prepared" 2>&1 >/dev/null | tail -1
  done
done

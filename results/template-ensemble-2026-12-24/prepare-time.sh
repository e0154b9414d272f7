#!/usr/bin/env bash
# `rayemb prepare` of the example CT with the templates embedded with the weights' shift
# ensemble (9 passes per template, the default) and without it (1 pass), alternating, twice
# each, in one run; the CPU named in prepare-time.txt. Usage: results/template-ensemble-2026-12-24/prepare-time.sh
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
cd "$here/../.."
shared="${SHARED:-../shared}"
cargo build --release -p rayemb-cli 2>/dev/null
r=target/release/rayemb
tmp=$(mktemp -d)
grep -m1 "model name" /proc/cpuinfo
for i in 1 2; do
  for mode in default none; do
    cfg=(); [ $mode = none ] && cfg=(--config "$here/no-template-ensemble.json")
    /usr/bin/time -f "$mode run $i: %e s wall, %M KB peak" \
      $r prepare --ct "$shared/data/cxr.nii.gz" --mask "$shared/data/mask.nii.gz" \
      --xray "$shared/eval-dev/case000/image.npy" --sdd 1020 --pixel-spacing 1.171875 \
      "${cfg[@]}" --out "$tmp/$mode.prepared" 2>&1 >/dev/null | tail -1
  done
done
rm -rf "$tmp"

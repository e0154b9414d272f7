#!/usr/bin/env bash
# Issue 36: where one `rayemb register --prepared` call spends its time, before and after this
# session's changes, measured in one run on this machine (nothing else running): the example CT
# with cxr.safetensors (no shift ensemble) and with the default encoder (3 x 3 shift ensemble),
# three eval-dev views each, the stage times the command prints (milliseconds). OLD is a
# `rayemb` built from the commit before (git worktree + cargo build --release -p rayemb-cli);
# RAYEMB_SIMD=baseline runs the new binary without AVX2.
# Usage: OLD=/tmp/old-target/release/rayemb results/speed-2026-12-24/profile.sh > profile.txt
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
cd "$here/../.."
shared="${SHARED:-../shared}"
new=target/release/rayemb
old="${OLD:?the rayemb binary of the commit before}"
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
geom=(--sdd 1020 --pixel-spacing 1.171875)
lscpu | grep -m1 "Model name"
echo "cores: $(nproc)"
for w in cxr patient-wide; do
  for bin in old new; do
    b=$old; [ $bin = new ] && b=$new
    s=$(date +%s.%N)
    $b prepare --ct "$shared/data/cxr.nii.gz" --mask "$shared/data/mask.nii.gz" --xray "$shared/eval-dev/case000/image.npy" \
      "${geom[@]}" --weights weights/$w.safetensors --out "$tmp/$w-$bin.prepared" > /dev/null 2>&1
    echo "prepare $w $bin: $(echo "$(date +%s.%N) - $s" | bc) s"
  done
  for c in case000 case001 case002; do
    for run in old new new-baseline; do
      b=$new; p="$tmp/$w-new.prepared"; env=()
      [ $run = old ] && { b=$old; p="$tmp/$w-old.prepared"; }
      [ $run = new-baseline ] && env=(RAYEMB_SIMD=baseline)
      env "${env[@]}" $b register --prepared "$p" --xray "$shared/eval-dev/$c/image.npy" "${geom[@]}" \
        --weights weights/$w.safetensors 2>/dev/null |
        jq -c --arg w $w --arg c $c --arg r $run '{weights: $w, case: $c, run: $r, total: .timings_ms.total, load: .timings_ms.prepare, read: .timings_ms.read, landmarks: .timings_ms.register.landmarks_ms, pnp: .timings_ms.register.pnp_ms, refine: .timings_ms.register.refine_ms, check: .timings_ms.register.check_ms, hypothesis}'
    done
  done
done

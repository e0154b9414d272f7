#!/usr/bin/env bash
# One physical effect at a time: the first 8 eval-vhf views simulated with everything off
# (clean.json: 80 kV, no scatter, no noise, no saturation, no field edge, log display, no tools,
# and no body beyond the CT's ends) and then with one effect turned on at a time, at a few
# strengths. Every variant's views go
# into one set (data/physics/ablation-vhf/VARIANT-caseNNN) so that one register_eval run (one
# prepared CT) measures them all; analyse.py groups the lines by variant.
# Usage: results/physics-2026-12-23/ablation/make.sh   (from anywhere; ~15 min on 2 cores)
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
cd "$here/../../.."
shared="${SHARED:-../shared}"
n="${CASES:-8}"
out=data/physics/ablation-vhf
tmp=data/physics/ablation-vhf-tmp
rm -rf "$out" "$tmp"; mkdir -p "$out" "$tmp/cfg"
cargo build --release --example make_physics_set
bin=target/release/examples/make_physics_set
clean="$here/clean.json"
variant() { # name, jq filter on clean.json, body extension (mm)
  local name=$1 filter=$2 ext=${3:-0}
  jq "$filter" "$clean" > "$tmp/cfg/$name.json"
  $bin "$shared/eval-vhf" "$shared/data/vhf.nii.gz" "$shared/data/vhf_bone.nii.gz" --out "$tmp/$name" \
    --seed 1 --cases "$n" --body-extension "$ext" --randomizer "$tmp/cfg/$name.json" \
    | jq -c --arg v "$name" '. + {variant: $v}'
  for c in "$tmp/$name"/case*; do mv "$c" "$out/$name-$(basename "$c")"; done
  cp "$tmp/$name/landmarks.json" "$out/landmarks.json"
}
variant clean '.'
for e in 50 150; do variant "extension-$e" '.' "$e"; done
variant kvp-60 '.kvp = [60, 60]'
variant kvp-120 '.kvp = [120, 120] | .copper = [1.0, [0.2, 0.2]]'
variant blur-2.5 '.blur_px = [2.5, 2.5]'
variant heel-0.15 '.heel = [0.15, 0.15]'
for s in 0.3 1 3; do variant "scatter-$s" ".scatter = [1.0, [$s, $s], [40, 40]]"; done
for q in 2000 500 150; do variant "noise-$q" ".target_quanta = [$q, $q] | .electronic_noise = [2, 2]"; done
for f in 8 4 2; do variant "saturation-$f" ".saturation = [1.0, [$f, $f]]"; done
for e in 0.5 1 2; do variant "edge-$e" ".processing[0] = [$e, $e]"; done
variant gamma-0.7 '.processing[2] = [0.7, 0.7]'
variant raw '.raw = 1.0'
variant inverted '.processing[3] = 1.0'
variant intensifier '.intensifier = [1.0, [0.9, 0.9], [0.2, 0.2]]'
variant collimator '.collimator = [1.0, [0.1, 0.2]]'
variant tools '.tool_counts = [1.0, 1.0, 0.5] | .tool_chances = [0.3, 0.25, 0.5]'
rm -rf "$tmp"

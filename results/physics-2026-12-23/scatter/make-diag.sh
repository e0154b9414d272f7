#!/usr/bin/env bash
# Scatter and the body beyond the scan on a CT the encoders trained on: the first 8 eval-dev
# views (the chest CT) made clean, with scatter (SPR 1, no grid) and with the body 150 mm beyond
# the scan, as ../ablation/make.sh makes the eval-vhf ones, into the git-ignored
# data/physics/diag-dev; then registered with the zero-shot and the stage-2 encoders (old
# similarity), and the stage-2 encoder's clean and scatter views again with two other
# similarities (sc-*.jsonl).
# Usage: results/physics-2026-12-23/scatter/make-diag.sh   (from anywhere; ~25 min on 2 cores)
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
cd "$here/../../.."
shared="${SHARED:-../shared}"
cargo build --release --example make_physics_set --example register_eval
clean=results/physics-2026-12-23/ablation/clean.json
bin=target/release/examples/make_physics_set
out=data/physics/diag-dev; tmp=data/physics/diag-dev-tmp
rm -rf $out $tmp; mkdir -p $out $tmp/cfg
variant() { local name=$1 filter=$2 ext=${3:-0}
  jq "$filter" $clean > $tmp/cfg/$name.json
  $bin "$shared/eval-dev" "$shared/data/cxr.nii.gz" "$shared/data/mask.nii.gz" --out $tmp/$name --seed 1 --cases 8 \
    --body-extension $ext --randomizer $tmp/cfg/$name.json > /dev/null
  for c in $tmp/$name/case*; do mv $c $out/$name-$(basename $c); done
  cp $tmp/$name/landmarks.json $out/landmarks.json
}
variant clean '.'
variant scatter-1 '.scatter = [1.0, [1, 1], [40, 40]]'
variant extension-150 '.' 150
rm -rf $tmp
eval=target/release/examples/register_eval
dev=("$shared/data/cxr.nii.gz" "$shared/data/mask.nii.gz")
old="$here/similarity-old.json" # the default before precise() took the gradient term
for w in patient-wide-without-vhf patient-wide-physics-without-vhf-stage2; do
  $eval $out "${dev[@]}" --weights weights/$w.safetensors --auto-fov --config "$old" > "$here/dev-$w.jsonl"
done
sub=$(mktemp -d)
for c in $out/scatter-1-case* $out/clean-case*; do ln -s "$PWD/$c" "$sub/"; done
cp $out/landmarks.json "$sub/"
for s in local-only local-grad; do
  $eval "$sub" "${dev[@]}" --weights weights/patient-wide-physics-without-vhf-stage2.safetensors --auto-fov \
    --config "$here/similarity-$s.json" > "$here/sc-$s.jsonl"
done
rm -rf "$sub"

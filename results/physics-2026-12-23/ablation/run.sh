#!/usr/bin/env bash
# Registers the ablation set (make.sh) as a user would (the field of view found in the pixels)
# with the zero-shot encoder (vhf in none of its scenes), and the variants with the body beyond
# the scan again with the refinement leaving those pixels out (--mask-beyond-scan).
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
cd "$here/../../.."
cargo build --release --example register_eval
eval=target/release/examples/register_eval
w=weights/patient-wide-without-vhf.safetensors
$eval data/physics/ablation-vhf ../shared/data/vhf.nii.gz ../shared/data/vhf_bone.nii.gz --weights $w --auto-fov \
  > "$here/register-zero-shot.jsonl"
python3 "$here/analyse.py" "$here/register-zero-shot.jsonl" --markdown > "$here/register-zero-shot.md"
# The stage-2 encoder on four variants (after the default began leaving the pixels beyond the
# scan out; the run above was before): which break remains.
sub=$(mktemp -d)
for v in clean extension-150 scatter-1 collimator; do
  for c in data/physics/ablation-vhf/$v-case*; do ln -s "$PWD/$c" "$sub/$(basename "$c")"; done
done
cp data/physics/ablation-vhf/landmarks.json "$sub/"
$eval "$sub" ../shared/data/vhf.nii.gz ../shared/data/vhf_bone.nii.gz \
  --weights weights/patient-wide-physics-without-vhf-stage2.safetensors --auto-fov > "$here/register-stage2-subset.jsonl"
rm -rf "$sub"

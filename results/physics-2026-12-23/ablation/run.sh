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

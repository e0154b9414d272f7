#!/usr/bin/env bash
# The physical benchmarks (scripts/make-physics-sets) registered with today's pipeline: each
# set without a field of view (as a user who passes none), with the one found in the pixels
# (--auto-fov), and with the recorded one (--recorded-fov, as a user passing --fov-circle).
set -euo pipefail
cd "$(dirname "$0")/../.."
out=results/physics-2026-12-23
cargo build --release --example register_eval
eval=target/release/examples/register_eval
for fov in none auto recorded; do
  flag=""; [ "$fov" = auto ] && flag=--auto-fov; [ "$fov" = recorded ] && flag=--recorded-fov
  $eval data/physics/eval-vhf ../shared/data/vhf.nii.gz ../shared/data/vhf_bone.nii.gz \
    --weights weights/patient-wide-without-vhf.safetensors $flag > $out/eval-vhf-zero-shot-fov-$fov.jsonl
  $eval data/physics/eval-dev data/cxr.nii.gz data/mask.nii.gz --weights weights/cxr.safetensors $flag \
    > $out/eval-dev-cxr-fov-$fov.jsonl
done

#!/usr/bin/env bash
# The encoder fine-tuned on physical views (scripts/train-physics) on the physical eval-vhf
# (zero-shot: vhf is in none of its scenes) and on the DiffDRR eval-vhf it must not get worse on.
set -euo pipefail
cd "$(dirname "$0")/../.."
out=results/physics-2026-12-23
w=weights/patient-wide-physics-without-vhf.safetensors
cargo build --release --example register_eval
eval=target/release/examples/register_eval
$eval data/physics/eval-vhf ../shared/data/vhf.nii.gz ../shared/data/vhf_bone.nii.gz --weights $w --auto-fov \
  --reject-outliers > $out/eval-vhf-physics-trained-fov-auto-reject-outliers.jsonl
# The same flags with the weights it was fine-tuned from, for comparison.
$eval data/physics/eval-vhf ../shared/data/vhf.nii.gz ../shared/data/vhf_bone.nii.gz \
  --weights weights/patient-wide-without-vhf.safetensors --auto-fov --reject-outliers \
  > $out/eval-vhf-zero-shot-fov-auto-reject-outliers.jsonl
$eval ../shared/eval-vhf ../shared/data/vhf.nii.gz ../shared/data/vhf_bone.nii.gz --weights $w \
  > $out/diffdrr-eval-vhf-physics-trained.jsonl

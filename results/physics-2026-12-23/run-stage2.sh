#!/usr/bin/env bash
# The second physical training stage (scripts/train-physics-stage2: the body beyond the scan in
# training) and the refinement without the pixels beyond the scan (--mask-beyond-scan), after
# the field-of-view detection stopped taking window-clipped bone for saturation.
#   run-stage2.sh [old|new|all]   old: the runs that need no stage-2 weights
set -euo pipefail
cd "$(dirname "$0")/../.."
out=results/physics-2026-12-23
what="${1:-all}"
cargo build --release --example register_eval
eval=target/release/examples/register_eval
vhf=(../shared/data/vhf.nii.gz ../shared/data/vhf_bone.nii.gz)
dev=(../shared/data/cxr.nii.gz ../shared/data/mask.nii.gz)
zs=weights/patient-wide-without-vhf.safetensors
w2=weights/patient-wide-physics-without-vhf-stage2.safetensors
if [ "$what" != new ]; then
  # Is leaving out the pixels beyond the scan harmless where the X-ray shows air there?
  $eval ../shared/eval-vhf "${vhf[@]}" --weights $zs --mask-beyond-scan > $out/diffdrr-eval-vhf-mask-beyond-scan.jsonl
  # The chest weights on the physical eval-dev, as a user would run them now.
  $eval data/physics/eval-dev "${dev[@]}" --auto-fov --reject-outliers --mask-beyond-scan \
    > $out/eval-dev-cxr-fov-auto-reject-mask.jsonl
fi
if [ "$what" != old ]; then
  $eval data/physics/eval-vhf "${vhf[@]}" --weights $w2 --auto-fov --reject-outliers --mask-beyond-scan \
    > $out/eval-vhf-stage2-fov-auto-reject-mask.jsonl
  $eval data/physics/eval-vhf "${vhf[@]}" --weights $w2 --auto-fov > $out/eval-vhf-stage2-fov-auto.jsonl
  $eval ../shared/eval-vhf "${vhf[@]}" --weights $w2 > $out/diffdrr-eval-vhf-stage2.jsonl
fi
if [ "$what" != new ]; then
  # The chest weights on the DiffDRR eval-dev with the pixels beyond the scan left out.
  $eval ../shared/eval-dev "${dev[@]}" --mask-beyond-scan > $out/diffdrr-eval-dev-cxr-mask-beyond-scan.jsonl
fi
if [ "$what" != new ]; then
  # eval-abdomen-pelvis under the new default (the pixels beyond the scan left out).
  $eval ../shared/eval-abdomen-pelvis ../shared/data/abdomen_pelvis.nii.gz ../shared/data/abdomen_pelvis_bone.nii.gz \
    --weights weights/patient-wide.safetensors > $out/diffdrr-eval-abdomen-pelvis-mask-beyond-scan.jsonl
fi
if [ "$what" != new ]; then
  # The same day's runs with the pixels beyond the scan kept, to compare with.
  $eval ../shared/eval-abdomen-pelvis ../shared/data/abdomen_pelvis.nii.gz ../shared/data/abdomen_pelvis_bone.nii.gz \
    --weights weights/patient-wide.safetensors --keep-beyond-scan > $out/diffdrr-eval-abdomen-pelvis-keep-beyond-scan.jsonl
  $eval ../shared/eval-vhf "${vhf[@]}" --weights $zs --keep-beyond-scan > $out/diffdrr-eval-vhf-keep-beyond-scan.jsonl
fi

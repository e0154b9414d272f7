#!/usr/bin/env bash
# The runs behind results/evaluate-2026-12-21 (issue 20), one after another on an idle machine.
set -x
D=results/evaluate-2026-12-21
R=target/release/rayemb
$R evaluate ../shared/eval-dev data/cxr.nii.gz data/mask.nii.gz --weights weights/cxr.safetensors \
  --tables $D/eval-dev.md --figures results/figures/eval-dev > $D/eval-dev.jsonl 2> $D/eval-dev.log
$R evaluate ../shared/eval-vhf ../shared/data/vhf.nii.gz ../shared/data/vhf_bone.nii.gz --weights weights/vhf.safetensors \
  --fixed-weights weights/fixed-landmark-vhf.safetensors --tables $D/eval-vhf-same-budget.md \
  --figures results/figures/eval-vhf > $D/eval-vhf-same-budget.jsonl 2> $D/eval-vhf-same-budget.log
$R evaluate ../shared/eval-vhf ../shared/data/vhf.nii.gz ../shared/data/vhf_bone.nii.gz --weights weights/patient-wide.safetensors \
  --fixed-weights weights/fixed-landmark-vhf.safetensors --no-baseline --tables $D/eval-vhf-patient-wide.md \
  > $D/eval-vhf-patient-wide.jsonl 2> $D/eval-vhf-patient-wide.log
$R evaluate ../shared/eval-dev data/cxr.nii.gz data/mask.nii.gz --weights weights/cxr.safetensors --no-baseline \
  --config $D/single-start.json --tables $D/eval-dev-single-start.md > $D/eval-dev-single-start.jsonl 2> $D/eval-dev-single-start.log
$R evaluate ../shared/eval-vhf ../shared/data/vhf.nii.gz ../shared/data/vhf_bone.nii.gz --weights weights/vhf.safetensors \
  --fixed-weights weights/fixed-landmark-vhf.safetensors --no-baseline --config $D/single-start.json \
  --tables $D/eval-vhf-same-budget-single-start.md > $D/eval-vhf-same-budget-single-start.jsonl 2> $D/eval-vhf-same-budget-single-start.log
# Both methods with the intensity-matched refinement (RefineConfig::intensity_matched).
$R evaluate ../shared/eval-vhf ../shared/data/vhf.nii.gz ../shared/data/vhf_bone.nii.gz --weights weights/vhf.safetensors \
  --fixed-weights weights/fixed-landmark-vhf.safetensors --no-baseline --match-intensity \
  --tables $D/eval-vhf-same-budget-match-intensity.md > $D/eval-vhf-same-budget-match-intensity.jsonl 2> $D/eval-vhf-same-budget-match-intensity.log
$R evaluate ../shared/eval-dev data/cxr.nii.gz data/mask.nii.gz --weights weights/cxr.safetensors --no-baseline --match-intensity \
  --tables $D/eval-dev-match-intensity.md > $D/eval-dev-match-intensity.jsonl 2> $D/eval-dev-match-intensity.log
# Where the objective peaks in depth (examples/depth_profile), into depth-profiles/.
P=target/release/examples/depth_profile
A="../shared/eval-vhf ../shared/data/vhf.nii.gz --cases 12"
$P $A > $D/depth-profiles/eval-vhf-12.jsonl
$P $A --ungamma > $D/depth-profiles/eval-vhf-12-ungamma.jsonl
$P $A --true-multiplier > $D/depth-profiles/eval-vhf-12-true-multiplier.jsonl
$P $A --ungamma --true-multiplier > $D/depth-profiles/eval-vhf-12-ungamma-true-multiplier.jsonl
$P $A --match-intensity-at 2 > $D/depth-profiles/eval-vhf-12-matched-at-2mm.jsonl

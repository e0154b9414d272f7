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
echo done > $D/DONE

#!/usr/bin/env bash
# The runs behind results/contrast-matching-2026-12-21 (issues 17 and 20), one after another on an
# otherwise idle machine (2 cores). The first three were run by hand before this script, the same way:
#   register_eval ... --weights results/finetune-weights/pw-10min.safetensors --match-contrast  (128 px fit; since
#     then --match-contrast fits at full resolution, so that run is kept as eval-vhf-pw-10min-binned-fit.jsonl)
#   ... --config contrast-depth-search.json  > eval-vhf-pw-10min-depth-search.jsonl (the same plus DepthSearch)
#   ... --config contrast-full-resolution.json > eval-vhf-pw-10min-full-resolution.jsonl (= --match-contrast now)
set -x
D=results/contrast-matching-2026-12-21
E=target/release/examples/register_eval
R=target/release/rayemb
$E ../shared/eval-vhf ../shared/data/vhf.nii.gz ../shared/data/vhf_bone.nii.gz \
  --weights weights/patient-wide-without-vhf.safetensors --match-contrast > $D/eval-vhf-zero-shot.jsonl
$E ../shared/eval-dev data/cxr.nii.gz data/mask.nii.gz --weights weights/cxr.safetensors --match-contrast > $D/eval-dev-cxr.jsonl
$E ../shared/eval-abdomen-pelvis ../shared/data/abdomen_pelvis.nii.gz ../shared/data/abdomen_pelvis_bone.nii.gz \
  --weights weights/patient-wide.safetensors --match-contrast > $D/eval-abdomen-pelvis-patient-wide.jsonl
$R evaluate ../shared/eval-vhf ../shared/data/vhf.nii.gz ../shared/data/vhf_bone.nii.gz --weights weights/vhf.safetensors \
  --fixed-weights weights/fixed-landmark-vhf.safetensors --no-baseline --match-contrast \
  --tables $D/evaluate-eval-vhf-same-budget.md > $D/evaluate-eval-vhf-same-budget.jsonl 2> $D/evaluate-eval-vhf-same-budget.log
$R evaluate ../shared/eval-dev data/cxr.nii.gz data/mask.nii.gz --weights weights/cxr.safetensors --no-baseline --match-contrast \
  --tables $D/evaluate-eval-dev.md > $D/evaluate-eval-dev.jsonl 2> $D/evaluate-eval-dev.log

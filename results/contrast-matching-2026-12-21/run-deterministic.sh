#!/usr/bin/env bash
# The register_eval runs of run.sh again after pose_gradient's sum was made deterministic (the runs of run.sh were
# measured with rayon's reduce, whose last bits varied from run to run); one after another on an otherwise idle machine.
set -x
D=results/contrast-matching-2026-12-21
E=target/release/examples/register_eval
$E ../shared/eval-vhf ../shared/data/vhf.nii.gz ../shared/data/vhf_bone.nii.gz \
  --weights results/finetune-weights/pw-10min.safetensors --match-contrast > $D/deterministic-eval-vhf-pw-10min.jsonl
$E ../shared/eval-vhf ../shared/data/vhf.nii.gz ../shared/data/vhf_bone.nii.gz \
  --weights weights/patient-wide-without-vhf.safetensors --match-contrast > $D/deterministic-eval-vhf-zero-shot.jsonl
$E ../shared/eval-dev data/cxr.nii.gz data/mask.nii.gz --weights weights/cxr.safetensors --match-contrast > $D/deterministic-eval-dev-cxr.jsonl
$E ../shared/eval-abdomen-pelvis ../shared/data/abdomen_pelvis.nii.gz ../shared/data/abdomen_pelvis_bone.nii.gz \
  --weights weights/patient-wide.safetensors --match-contrast > $D/deterministic-eval-abdomen-pelvis-patient-wide.jsonl

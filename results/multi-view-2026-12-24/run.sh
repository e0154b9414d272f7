#!/usr/bin/env bash
# View pairs of the three DiffDRR benchmarks (viewing axes 60-110 degrees apart), each view
# registered alone and each pair together, default encoder and settings:
#   results/multi-view-2026-12-24/run.sh
set -euo pipefail
cd "$(dirname "$0")/../.."
shared="${SHARED:-../shared}"
out=results/multi-view-2026-12-24
cargo build --release -p rayemb-cli
r=target/release/rayemb
$r evaluate --pairs "$shared/eval-dev" "$shared/data/cxr.nii.gz" "$shared/data/mask.nii.gz" --no-baseline --no-fixed > "$out/eval-dev.jsonl"
$r evaluate --pairs "$shared/eval-vhf" "$shared/data/vhf.nii.gz" "$shared/data/vhf_bone.nii.gz" --no-baseline --no-fixed > "$out/eval-vhf.jsonl"
$r evaluate --pairs "$shared/eval-abdomen-pelvis" "$shared/data/abdomen_pelvis.nii.gz" "$shared/data/abdomen_pelvis_bone.nii.gz" --no-baseline --no-fixed > "$out/eval-abdomen-pelvis.jsonl"

#!/usr/bin/env bash
# Issue 36, landmarks: the coarse-to-fine subspace search (TtaConfig::mode = CoarseToFine,
# factor 2, 4 candidates; c2f.json) in every TTA round instead of the exhaustive one,
# on the three DiffDRR benchmarks and the three physical sets, with the
# default encoder. The baseline is the exhaustive search:
# ../speed-2026-12-24/*-basin.jsonl. Needs scripts/make-physics-sets' data/physics/.
# Usage: results/c2f-2026-12-24/run.sh   (~10 min on 2 cores)
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
source "$here/../../scripts/eval-env.sh"
w=(--weights weights/patient-wide.safetensors)
phys=(--auto-fov --reject-outliers)
cfg=(--config "$here/c2f.json")
$e "$shared/eval-dev" "${dev[@]}" "${w[@]}" "${cfg[@]}" > "$here/diffdrr-dev.jsonl"
$e "$shared/eval-vhf" "${vhf[@]}" "${w[@]}" "${cfg[@]}" > "$here/diffdrr-vhf.jsonl"
$e "$shared/eval-abdomen-pelvis" "${abd[@]}" "${w[@]}" "${cfg[@]}" > "$here/diffdrr-abd.jsonl"
$e data/physics/eval-dev "${dev[@]}" "${phys[@]}" "${w[@]}" "${cfg[@]}" > "$here/phys-dev.jsonl"
$e data/physics/eval-vhf "${vhf[@]}" "${phys[@]}" "${w[@]}" "${cfg[@]}" > "$here/phys-vhf.jsonl"
$e data/physics/eval-abdomen-pelvis "${abd[@]}" "${phys[@]}" "${w[@]}" "${cfg[@]}" > "$here/phys-abd.jsonl"

#!/usr/bin/env bash
# The search over poses also when the tile check flags a sharp pose, the search's starts ranked
# by the check first (config.json: `search_starts.when_misaligned`, the default since), on every
# set of ../run.sh: the default registration as it stands after session 26, with its own tile
# check in each line (`alignment_tiles`, `alignment_aligned`, `Misaligned`). Views the check
# passes register as before.
# Usage: results/confidence-2026-12-24/when-misaligned/run.sh   (~40 min on 2 cores)
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
source "$here/../../../scripts/eval-env.sh"
c=(--config "$here/config.json" --auto-fov --reject-outliers)
w=(--weights weights/patient-wide.safetensors)
zs=(--weights weights/patient-wide-physics-without-vhf-stage2.safetensors)
$e data/physics/eval-vhf "${vhf[@]}" "${c[@]}" "${w[@]}" > "$here/phys-vhf.jsonl"
$e data/physics/eval-vhf "${vhf[@]}" "${c[@]}" "${zs[@]}" > "$here/zero-shot-phys-vhf.jsonl"
$e data/physics/eval-abdomen-pelvis "${abd[@]}" "${c[@]}" "${w[@]}" > "$here/phys-abd.jsonl"
$e data/physics/eval-dev "${dev[@]}" "${c[@]}" "${w[@]}" > "$here/phys-dev.jsonl"
$e "$shared/eval-dev" "${dev[@]}" --config "$here/config.json" "${w[@]}" > "$here/diffdrr-dev.jsonl"
$e "$shared/eval-vhf" "${vhf[@]}" --config "$here/config.json" "${w[@]}" > "$here/diffdrr-vhf.jsonl"
$e "$shared/eval-abdomen-pelvis" "${abd[@]}" --config "$here/config.json" "${w[@]}" > "$here/diffdrr-abd.jsonl"
# ../run.sh's ablation set (data/physics/ablation-vhf-sub).
$e data/physics/ablation-vhf-sub "${vhf[@]}" "${c[@]}" "${zs[@]}" > "$here/ablation.jsonl"

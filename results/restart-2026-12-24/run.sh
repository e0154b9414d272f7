#!/usr/bin/env bash
# Issue 36: two PnP starts that end the coarse levels at one optimum, refined at the finest level
# once (the one scoring higher there; one-finest.json, `restart_in_basin: false`) instead of both
# (the default), on the seven sets of ../confidence-2026-12-24/when-misaligned/run.sh, whose
# lines (the default registration at session 26's end) are the comparison: `summarise.py`.
# Usage: results/restart-2026-12-24/run.sh   (~30 min on 2 cores)
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
source "$here/../../scripts/eval-env.sh"
c=(--config "$here/one-finest.json")
p=(--auto-fov --reject-outliers)
w=(--weights weights/patient-wide.safetensors)
zs=(--weights weights/patient-wide-physics-without-vhf-stage2.safetensors)
$e "$shared/eval-dev" "${dev[@]}" "${c[@]}" "${w[@]}" > "$here/diffdrr-dev.jsonl"
$e "$shared/eval-vhf" "${vhf[@]}" "${c[@]}" "${w[@]}" > "$here/diffdrr-vhf.jsonl"
$e "$shared/eval-abdomen-pelvis" "${abd[@]}" "${c[@]}" "${w[@]}" > "$here/diffdrr-abd.jsonl"
$e data/physics/eval-dev "${dev[@]}" "${c[@]}" "${p[@]}" "${w[@]}" > "$here/phys-dev.jsonl"
$e data/physics/eval-abdomen-pelvis "${abd[@]}" "${c[@]}" "${p[@]}" "${w[@]}" > "$here/phys-abd.jsonl"
$e data/physics/eval-vhf "${vhf[@]}" "${c[@]}" "${p[@]}" "${w[@]}" > "$here/phys-vhf.jsonl"
$e data/physics/eval-vhf "${vhf[@]}" "${c[@]}" "${p[@]}" "${zs[@]}" > "$here/zero-shot-phys-vhf.jsonl"

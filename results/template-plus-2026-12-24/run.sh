#!/usr/bin/env bash
# Issue 36: the templates embedded with a plus of five shifts (plus.json: the 3 x 3 grid's
# centre and its four neighbours along the axes) instead of all nine, the X-rays with the
# weights' nine, on the seven sets of ../restart-2026-12-24/run.sh, against the default on the
# same binary's codes (../volume-codes-2026-12-24/): summarise.sh. The preparation times: prepare-time.sh.
# Usage: results/template-plus-2026-12-24/run.sh   (~25 min on 2 cores)
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
source "$here/../../scripts/eval-env.sh"
c=(--config "$here/plus.json")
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

#!/usr/bin/env bash
# Registers the seven benchmark sets that session 27's comparisons share with one config, each
# set's lines into OUT/<set>.jsonl: the three DiffDRR benchmarks and the physical eval-dev,
# eval-abdomen-pelvis and eval-vhf with the default encoder, and the physical eval-vhf zero-shot
# (patient-wide-physics-without-vhf-stage2); the physical sets with --auto-fov --reject-outliers.
# Needs scripts/make-physics-sets' data/physics/.
# Usage: scripts/eval-seven-sets.sh CONFIG.json OUT   (~6-25 min on 2 cores)
set -euo pipefail
config="$(cd "$(dirname "$1")" && pwd)/$(basename "$1")"
out="$(mkdir -p "$2" && cd "$2" && pwd)"
source "$(dirname "${BASH_SOURCE[0]}")/eval-env.sh"
c=(--config "$config")
p=(--auto-fov --reject-outliers)
w=(--weights weights/patient-wide.safetensors)
zs=(--weights weights/patient-wide-physics-without-vhf-stage2.safetensors)
$e "$shared/eval-dev" "${dev[@]}" "${c[@]}" "${w[@]}" > "$out/diffdrr-dev.jsonl"
$e "$shared/eval-vhf" "${vhf[@]}" "${c[@]}" "${w[@]}" > "$out/diffdrr-vhf.jsonl"
$e "$shared/eval-abdomen-pelvis" "${abd[@]}" "${c[@]}" "${w[@]}" > "$out/diffdrr-abd.jsonl"
$e data/physics/eval-dev "${dev[@]}" "${c[@]}" "${p[@]}" "${w[@]}" > "$out/phys-dev.jsonl"
$e data/physics/eval-abdomen-pelvis "${abd[@]}" "${c[@]}" "${p[@]}" "${w[@]}" > "$out/phys-abd.jsonl"
$e data/physics/eval-vhf "${vhf[@]}" "${c[@]}" "${p[@]}" "${w[@]}" > "$out/phys-vhf.jsonl"
$e data/physics/eval-vhf "${vhf[@]}" "${c[@]}" "${p[@]}" "${zs[@]}" > "$out/zero-shot-phys-vhf.jsonl"

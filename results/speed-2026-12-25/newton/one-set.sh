#!/usr/bin/env bash
# One of the seven sets of scripts/eval-seven-sets.sh, by the register_eval BIN with CONFIG, into
# OUT/SET.jsonl; EXTRA=... adds flags (e.g. EXTRA=--newton-finish, EXTRA="--seed 1").
# Usage: results/speed-2026-12-25/newton/one-set.sh BIN CONFIG SET OUT
# Sets: diffdrr-dev diffdrr-vhf diffdrr-abd phys-dev phys-abd phys-vhf zero-shot-phys-vhf.
set -euo pipefail
E=$1 source "$(dirname "${BASH_SOURCE[0]}")/../../../scripts/eval-env.sh"
config=$2; s=$3; out=$4; mkdir -p "$out"
c=(--config "$config" ${EXTRA:-}); p=(--auto-fov --reject-outliers)
w=(--weights weights/patient-wide.safetensors); zs=(--weights weights/patient-wide-physics-without-vhf-stage2.safetensors)
case $s in
 diffdrr-dev) $e "$shared/eval-dev" "${dev[@]}" "${c[@]}" "${w[@]}" ;;
 diffdrr-vhf) $e "$shared/eval-vhf" "${vhf[@]}" "${c[@]}" "${w[@]}" ;;
 diffdrr-abd) $e "$shared/eval-abdomen-pelvis" "${abd[@]}" "${c[@]}" "${w[@]}" ;;
 phys-dev) $e data/physics/eval-dev "${dev[@]}" "${c[@]}" "${p[@]}" "${w[@]}" ;;
 phys-abd) $e data/physics/eval-abdomen-pelvis "${abd[@]}" "${c[@]}" "${p[@]}" "${w[@]}" ;;
 phys-vhf) $e data/physics/eval-vhf "${vhf[@]}" "${c[@]}" "${p[@]}" "${w[@]}" ;;
 zero-shot-phys-vhf) $e data/physics/eval-vhf "${vhf[@]}" "${c[@]}" "${p[@]}" "${zs[@]}" ;;
esac > "$out/$s.jsonl"

#!/usr/bin/env bash
# One benchmark set registered by the register_eval BIN with the encoder WEIGHTS and the
# default config (../speed-2026-12-25/default.json), into OUT/SET.jsonl; EXTRA=... adds flags
# (EXTRA="--seed 1"). The physical sets take --auto-fov --reject-outliers, as
# ../speed-2026-12-25/newton/one-set.sh does.
# Usage: results/outside-fov-2026-12-25/run.sh BIN WEIGHTS SET OUT
# Sets: diffdrr-dev diffdrr-vhf diffdrr-abd phys-dev phys-abd phys-vhf.
set -euo pipefail
E=$1 source "$(dirname "${BASH_SOURCE[0]}")/../../scripts/eval-env.sh"
weights=$2; s=$3; out=$4; mkdir -p "$out"
c=(--config results/speed-2026-12-25/default.json ${EXTRA:-} --weights "$weights"); p=(--auto-fov --reject-outliers)
case $s in
 diffdrr-dev) $e "$shared/eval-dev" "${dev[@]}" "${c[@]}" ;;
 diffdrr-vhf) $e "$shared/eval-vhf" "${vhf[@]}" "${c[@]}" ;;
 diffdrr-abd) $e "$shared/eval-abdomen-pelvis" "${abd[@]}" "${c[@]}" ;;
 phys-dev) $e data/physics/eval-dev "${dev[@]}" "${c[@]}" "${p[@]}" ;;
 phys-abd) $e data/physics/eval-abdomen-pelvis "${abd[@]}" "${c[@]}" "${p[@]}" ;;
 phys-vhf) $e data/physics/eval-vhf "${vhf[@]}" "${c[@]}" "${p[@]}" ;;
esac > "$out/$s.jsonl"

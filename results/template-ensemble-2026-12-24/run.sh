#!/usr/bin/env bash
# Issue 36, preparation time: the templates embedded without the shift ensemble (one encoder
# pass per template instead of nine; `PrepareConfig::template_ensemble`), the X-rays still with
# the weights' ensemble, on the three DiffDRR benchmarks and the three physical sets, with the
# default encoder. The baseline is the same registration with the ensemble on both sides:
# ../speed-2026-12-24/*-basin.jsonl. Needs scripts/make-physics-sets' data/physics/.
# Usage: results/template-ensemble-2026-12-24/run.sh   (~15 min on 2 cores)
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
source "$here/../../scripts/eval-env.sh"
w=(--weights weights/patient-wide.safetensors)
phys=(--auto-fov --reject-outliers)
cfg=(--config "$here/no-template-ensemble.json")
$e "$shared/eval-dev" "${dev[@]}" "${w[@]}" "${cfg[@]}" > "$here/diffdrr-dev.jsonl"
$e "$shared/eval-vhf" "${vhf[@]}" "${w[@]}" "${cfg[@]}" > "$here/diffdrr-vhf.jsonl"
$e "$shared/eval-abdomen-pelvis" "${abd[@]}" "${w[@]}" "${cfg[@]}" > "$here/diffdrr-abd.jsonl"
$e data/physics/eval-dev "${dev[@]}" "${phys[@]}" "${w[@]}" "${cfg[@]}" > "$here/phys-dev.jsonl"
$e data/physics/eval-vhf "${vhf[@]}" "${phys[@]}" "${w[@]}" "${cfg[@]}" > "$here/phys-vhf.jsonl"
$e data/physics/eval-abdomen-pelvis "${abd[@]}" "${phys[@]}" "${w[@]}" "${cfg[@]}" > "$here/phys-abd.jsonl"

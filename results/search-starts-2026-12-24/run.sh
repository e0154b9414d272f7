#!/usr/bin/env bash
# The search over poses (`RegistrationConfig::search_starts`, the default since this run) on the
# six sets with the default encoder, against results/hypotheses-2026-12-24 (the same registration
# without it); and the zero-shot encoder on the physical eval-vhf without and with it. Needs
# scripts/make-physics-sets' data/physics/. Then summarise.sh.
# Usage: results/search-starts-2026-12-24/run.sh   (~20 min on 2 cores)
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
"$here/../../scripts/eval-six-sets" "$here"
source "$here/../../scripts/eval-env.sh"
zs=(--auto-fov --reject-outliers --weights weights/patient-wide-physics-without-vhf-stage2.safetensors)
$e data/physics/eval-vhf "${vhf[@]}" "${zs[@]}" --no-search > "$here/zero-shot-phys-vhf-baseline.jsonl"
$e data/physics/eval-vhf "${vhf[@]}" "${zs[@]}" > "$here/zero-shot-phys-vhf.jsonl"

#!/usr/bin/env bash
# The search over poses on eight variants of the one-effect-at-a-time ablation
# (results/physics-2026-12-23/ablation/make.sh's data/physics/ablation-vhf: clean, collimator
# blades, the body 50 and 150 mm beyond the scan, saturation at 2x, scatter-to-primary 0.3, 1
# and 3), 64 views, with the zero-shot encoder, without and with the search. Then
# ../../physics-2026-12-23/ablation/analyse.py on each file.
# Usage: results/search-starts-2026-12-24/ablation/run.sh   (~10 min on 2 cores)
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
source "$here/../../../scripts/eval-env.sh"
sub=data/physics/ablation-vhf-sub
rm -rf "$sub"; mkdir -p "$sub"; cp data/physics/ablation-vhf/landmarks.json "$sub/"
for v in clean collimator extension-150 extension-50 saturation-2 scatter-0.3 scatter-1 scatter-3; do
  for c in data/physics/ablation-vhf/"$v"-case*; do ln -s "$(realpath "$c")" "$sub/$(basename "$c")"; done
done
w=(--weights weights/patient-wide-physics-without-vhf-stage2.safetensors --auto-fov --reject-outliers)
$e "$sub" "${vhf[@]}" "${w[@]}" --no-search > "$here/no-search.jsonl"
$e "$sub" "${vhf[@]}" "${w[@]}" > "$here/search.jsonl"

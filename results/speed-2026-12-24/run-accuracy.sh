#!/usr/bin/env bash
# Issue 36: the default registration after the AVX2 ray marcher and the pruned second hypothesis
# (after the coarser levels, only the start that scores higher runs the finest, unless both
# ended at one optimum; `*-basin.jsonl`), against the same binary refining both starts to the end
# (no-prune.json; `*-full.jsonl`, not run this session), on the three DiffDRR benchmarks
# and the three physical sets, with the default encoder (the runs before the change, with the same
# weights: ../physics-2026-12-24/twin/). Needs scripts/make-physics-sets'
# data/physics/ (f32-sums/ holds an earlier state's runs). Usage: [MODES="pruned full"] results/speed-2026-12-24/run-accuracy.sh   (~40 min on 2 cores)
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
source "$here/../../scripts/eval-env.sh"
w=(--weights weights/patient-wide.safetensors)
phys=(--auto-fov --reject-outliers)
for mode in ${MODES:-pruned full}; do
  cfg=()
  [ "$mode" = full ] && cfg=(--config "$here/no-prune.json")
  tag=$mode; [ $mode = pruned ] && tag=basin
  $e "$shared/eval-dev" "${dev[@]}" "${w[@]}" "${cfg[@]}" > "$here/diffdrr-dev-$tag.jsonl"
  $e "$shared/eval-vhf" "${vhf[@]}" "${w[@]}" "${cfg[@]}" > "$here/diffdrr-vhf-$tag.jsonl"
  $e "$shared/eval-abdomen-pelvis" "${abd[@]}" "${w[@]}" "${cfg[@]}" > "$here/diffdrr-abd-$tag.jsonl"
  $e data/physics/eval-dev "${dev[@]}" "${phys[@]}" "${w[@]}" "${cfg[@]}" > "$here/phys-dev-$tag.jsonl"
  $e data/physics/eval-vhf "${vhf[@]}" "${phys[@]}" "${w[@]}" "${cfg[@]}" > "$here/phys-vhf-$tag.jsonl"
  $e data/physics/eval-abdomen-pelvis "${abd[@]}" "${phys[@]}" "${w[@]}" "${cfg[@]}" > "$here/phys-abd-$tag.jsonl"
done

#!/usr/bin/env bash
# Confidence signals at registered poses. The registration of results/search-starts-2026-12-24
# (config.json: today's default with `search_starts.when_misaligned` off, as it was when these
# runs were made; each view's pose now in its JSON line) on the physical
# sets with the default encoder, the zero-shot encoder on the physical eval-vhf and the ablation
# variants of results/search-starts-2026-12-24/ablation, and the three DiffDRR sets; then
# tools/confidence_probe on every run. Needs scripts/make-physics-sets' data/physics/ and
# results/physics-2026-12-23/ablation/make.sh's data/physics/ablation-vhf.
# Usage: results/confidence-2026-12-24/run.sh [SET...]   (~35 min on 2 cores for all)
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
source "$here/../../scripts/eval-env.sh"
cargo build --release --example confidence_probe
probe=target/release/examples/confidence_probe
w=(--weights weights/patient-wide.safetensors)
zs=(--weights weights/patient-wide-physics-without-vhf-stage2.safetensors)
phys=(--auto-fov --reject-outliers)
cfg=(--config "$here/config.json")
one() { # name, dataset, CT and mask (2), register_eval flags...
  local name=$1 set=$2 ct=$3 mask=$4; shift 4
  $e "$set" "$ct" "$mask" "${cfg[@]}" "$@" > "$here/$name.jsonl"
  local fov=(); [[ " $* " == *" --auto-fov "* ]] && fov=(--auto-fov)
  $probe "$set" "$here/$name.jsonl" "$ct" "$mask" "${fov[@]}" > "$here/$name.probe.jsonl"
}
sub=data/physics/ablation-vhf-sub
ablation_set() {
  rm -rf "$sub"; mkdir -p "$sub"; cp data/physics/ablation-vhf/landmarks.json "$sub/"
  for v in clean collimator extension-150 extension-50 saturation-2 scatter-0.3 scatter-1 scatter-3; do
    for c in data/physics/ablation-vhf/"$v"-case*; do ln -s "$(realpath "$c")" "$sub/$(basename "$c")"; done
  done
}
sets=("${@:-zero-shot-phys-vhf phys-vhf phys-dev phys-abd ablation diffdrr-dev diffdrr-vhf diffdrr-abd}")
for s in ${sets[@]}; do
  case $s in
    zero-shot-phys-vhf) one "$s" data/physics/eval-vhf "${vhf[@]}" "${phys[@]}" "${zs[@]}" ;;
    phys-vhf) one "$s" data/physics/eval-vhf "${vhf[@]}" "${phys[@]}" "${w[@]}" ;;
    phys-dev) one "$s" data/physics/eval-dev "${dev[@]}" "${phys[@]}" "${w[@]}" ;;
    phys-abd) one "$s" data/physics/eval-abdomen-pelvis "${abd[@]}" "${phys[@]}" "${w[@]}" ;;
    ablation) ablation_set; one "$s" "$sub" "${vhf[@]}" "${phys[@]}" "${zs[@]}" ;;
    diffdrr-dev) one "$s" "$shared/eval-dev" "${dev[@]}" "${w[@]}" ;;
    diffdrr-vhf) one "$s" "$shared/eval-vhf" "${vhf[@]}" "${w[@]}" ;;
    diffdrr-abd) one "$s" "$shared/eval-abdomen-pelvis" "${abd[@]}" "${w[@]}" ;;
  esac
done

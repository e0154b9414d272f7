#!/usr/bin/env bash
# Session 32: collimator blades found across their penumbra, and PnP's mirror rule.
#   fov-detection-before.jsonl, fov-detection.jsonl: tools/fov_eval on the three physical and the
#     three DiffDRR benchmarks, the commit before and this one.
#   gap/: the four physical sets (scripts/eval-seven-sets.sh's), blades only;
#   gap-pnp/: the four again with the mirror rule too (this commit).
#   probe.jsonl: tools/search_probe on two of the views still over 10 mm (probe-before-blades.jsonl:
#     five views with the blades as the commit before found them, --refine-top 3).
# Usage: results/fov-blades-2026-12-25/run.sh   (about 10 min on 2 cores)
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../.."
out=results/fov-blades-2026-12-25
cargo build --release --example fov_eval --example register_eval --example search_probe
target/release/examples/fov_eval data/physics/eval-dev data/physics/eval-vhf data/physics/eval-abdomen-pelvis \
  ../shared/eval-dev ../shared/eval-vhf ../shared/eval-abdomen-pelvis > $out/fov-detection.jsonl
mkdir -p /tmp/rayemb-bin && cp target/release/examples/register_eval /tmp/rayemb-bin/register_eval
for s in phys-dev phys-abd phys-vhf zero-shot-phys-vhf; do
  results/speed-2026-12-25/newton/one-set.sh /tmp/rayemb-bin/register_eval results/speed-2026-12-25/default.json $s $out/gap-pnp
done
python3 results/speed-2026-12-25/compare.py results/speed-2026-12-25/kept $out/gap-pnp
target/release/examples/search_probe data/physics/eval-vhf ../shared/data/vhf.nii.gz ../shared/data/vhf_bone.nii.gz \
  --weights weights/patient-wide.safetensors --auto-fov --reject-outliers --cases case006,case008 \
  --refine-top 8 > $out/probe.jsonl
# The search's 40 best hits of three views (probe-top40.jsonl), and the candidates at each view's own
# depth (probe-distances.jsonl: 850 mm plus the depth offset probe-top40 shows for its hits).
p=(data/physics/eval-vhf ../shared/data/vhf.nii.gz ../shared/data/vhf_bone.nii.gz --weights weights/patient-wide.safetensors --auto-fov --reject-outliers)
target/release/examples/search_probe "${p[@]}" --cases case005,case006,case022 --refine-top 0 --top 40 > $out/probe-top40.jsonl
for c in "case005 896" "case006 889" "case022 867"; do
  set -- $c
  target/release/examples/search_probe "${p[@]}" --cases $1 --refine-top 3 --top 8 --distances $2
done > $out/probe-distances.jsonl

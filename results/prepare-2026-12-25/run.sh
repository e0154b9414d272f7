#!/usr/bin/env bash
# Session 32: the templates' shift ensemble with the stages up to stride 4 shared (shared-stages.patch,
# not landed; applied, RAYEMB_SHARED_STAGES=1 turns it on, for the templates and the query alike).
#   prepare: `rayemb prepare` of the example CT, the patch's two settings alternating, twice;
#   shared/, shared-seed1/: the seven sets with it, seeds 0 and 1; base-seed1/: without it, seed 1
#   (seed 0 without it: ../speed-2026-12-25/kept/ for the DiffDRR sets and
#   ../fov-blades-2026-12-25/gap-pnp/ for the physical ones, the same binary's poses).
# Usage (on a tree with the patch applied): results/prepare-2026-12-25/run.sh
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../.."
out=results/prepare-2026-12-25
cargo build --release -p rayemb-cli --example register_eval
grep -m1 "model name" /proc/cpuinfo
for v in 0 1 0 1; do
  RAYEMB_SHARED_STAGES=$v /usr/bin/time -f "shared=$v %e s wall, %M KB" target/release/rayemb prepare \
    --ct ../shared/data/cxr.nii.gz --mask ../shared/data/mask.nii.gz --xray ../shared/eval-dev/case000/image.npy \
    --sdd 1020 --pixel-spacing 1.171875 --out /tmp/p-$v.prepared 2>&1 >/dev/null | tail -1
done
mkdir -p /tmp/rayemb-bin && cp target/release/examples/register_eval /tmp/rayemb-bin/register_eval
sets="diffdrr-dev diffdrr-vhf diffdrr-abd phys-dev phys-abd phys-vhf zero-shot-phys-vhf"
for s in $sets; do
  RAYEMB_SHARED_STAGES=1 results/speed-2026-12-25/newton/one-set.sh /tmp/rayemb-bin/register_eval results/speed-2026-12-25/default.json $s $out/shared
  RAYEMB_SHARED_STAGES=1 EXTRA="--seed 1" results/speed-2026-12-25/newton/one-set.sh /tmp/rayemb-bin/register_eval results/speed-2026-12-25/default.json $s $out/shared-seed1
  EXTRA="--seed 1" results/speed-2026-12-25/newton/one-set.sh /tmp/rayemb-bin/register_eval results/speed-2026-12-25/default.json $s $out/base-seed1
done
python3 $out/summary.py $out/base-seed1 $out/shared $out/shared-seed1

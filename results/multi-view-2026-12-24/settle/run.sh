#!/usr/bin/env bash
# The joint refinement's Settle phase on the pairs of eval-dev's first 12 views: the default
# (25 iterations halving every 5), 50 halving every 10 (long.json), and none (none.json).
# Times are not comparable: the runs shared the machine with a build.
set -euo pipefail
cd "$(dirname "$0")/../../.."
r=target/release/rayemb
d=results/multi-view-2026-12-24/settle
set_args=(../shared/eval-dev ../shared/data/cxr.nii.gz ../shared/data/mask.nii.gz --no-baseline --no-fixed --cases 12)
for c in long none; do
  $r evaluate --pairs "${set_args[@]}" --config $d/$c.json > $d/$c.jsonl
done
$r evaluate --pairs "${set_args[@]}" > $d/default.jsonl

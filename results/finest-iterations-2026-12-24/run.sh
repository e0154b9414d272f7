#!/usr/bin/env bash
# Issue 36: the finest refinement level in 10 iterations instead of 15 (ten.json: the default
# config of ../confidence-2026-12-24/when-misaligned/config.json with `refine.levels[2].iterations`
# 10), on 16-bit voxel codes, on the seven sets of ../restart-2026-12-24/run.sh, against the
# default on the same codes (../volume-codes-2026-12-24/): summarise.sh.
# Usage: results/finest-iterations-2026-12-24/run.sh   (~6-25 min on 2 cores)
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
"$here/../../scripts/eval-seven-sets.sh" "$here/ten.json" "$here"

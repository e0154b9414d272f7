#!/usr/bin/env bash
# Issue 36: the ray marcher reading its volumes as 16-bit codes (MarchVolume) instead of f32, the
# default registration otherwise, on the seven sets of ../restart-2026-12-24/run.sh, against the
# same registration on f32 volumes (../confidence-2026-12-24/when-misaligned/, whose poses the
# commit before this change gives to the last bit): ../restart-2026-12-24/summarise.py "$here".
# Usage: results/volume-codes-2026-12-24/run.sh   (~6-25 min on 2 cores)
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
"$here/../../scripts/eval-seven-sets.sh" "$here/default.json" "$here"

#!/usr/bin/env bash
# Issue 34: the default registration, whose refinement now ends with a depth search on the
# 256 px working image (DepthSearch::at_working_resolution), on the seven sets, against the same
# registration without it (../volume-codes-2026-12-24/, whose poses the commit before this change
# gives to the last bit): ../restart-2026-12-24/summarise.py "$here" "depth search at 256 px"
# ../volume-codes-2026-12-24 > summary.txt; depth_errors.py splits each view's error along and
# across the beam. The variants (variants/*.json, each with its runs) ran through
# register_eval --config on some of the sets the same way (the 128 px and full-CT variants with
# the search still at the end of the last level, the commit before this change).
# Usage: results/depth-search-2026-12-24/run.sh   (~10-25 min on 2 cores)
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
"$here/../../scripts/eval-seven-sets.sh" "$here/default.json" "$here"

#!/usr/bin/env bash
# Issue 36: two PnP starts that end the coarse levels at one optimum, refined at the finest level
# once (the one scoring higher there; one-finest.json, `restart_in_basin: false`) instead of both
# (the default), on the seven sets of ../confidence-2026-12-24/when-misaligned/run.sh, whose
# lines (the default registration at session 26's end) are the comparison: `summarise.py`.
# Usage: results/restart-2026-12-24/run.sh   (~6-25 min on 2 cores)
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
"$here/../../scripts/eval-seven-sets.sh" "$here/one-finest.json" "$here"

#!/usr/bin/env bash
# Issue 36: the templates embedded with a plus of five shifts (plus.json: the 3 x 3 grid's
# centre and its four neighbours along the axes) instead of all nine, the X-rays with the
# weights' nine, on the seven sets of ../restart-2026-12-24/run.sh, against the default on the
# same binary's codes (../volume-codes-2026-12-24/): summarise.sh. The preparation times: prepare-time.sh.
# Usage: results/template-plus-2026-12-24/run.sh   (~6-25 min on 2 cores)
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
"$here/../../scripts/eval-seven-sets.sh" "$here/plus.json" "$here"

#!/usr/bin/env bash
# Issue 36: how often both PnP starts run the finest refinement level (`finest_level_starts` 2,
# their coarse results in one basin) with today's default encoder and registration, on the three
# DiffDRR benchmarks and the three physical sets, and what the second start costs per view.
# Usage: results/hypotheses-2026-12-24/run.sh && results/hypotheses-2026-12-24/summarise.sh   (~9 min on 2 cores)
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
"$here/../../scripts/eval-six-sets" "$here"

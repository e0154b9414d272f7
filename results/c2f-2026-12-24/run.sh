#!/usr/bin/env bash
# Issue 36, landmarks: the coarse-to-fine subspace search (TtaConfig::mode = CoarseToFine,
# factor 2, 4 candidates; c2f.json) in every TTA round instead of the exhaustive one,
# on the three DiffDRR benchmarks and the three physical sets, with the
# default encoder. The baseline is the exhaustive search:
# ../speed-2026-12-24/*-basin.jsonl. Needs scripts/make-physics-sets' data/physics/.
# Usage: results/c2f-2026-12-24/run.sh   (~10 min on 2 cores)
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
"$here/../../scripts/eval-six-sets" "$here" --config "$here/c2f.json"

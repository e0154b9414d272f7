#!/usr/bin/env bash
# Issue 36, preparation time: the templates embedded without the shift ensemble (one encoder
# pass per template instead of nine; `PrepareConfig::template_ensemble`), the X-rays still with
# the weights' ensemble, on the three DiffDRR benchmarks and the three physical sets, with the
# default encoder. The baseline is the same registration with the ensemble on both sides:
# ../speed-2026-12-24/*-basin.jsonl. Needs scripts/make-physics-sets' data/physics/.
# Usage: results/template-ensemble-2026-12-24/run.sh   (~15 min on 2 cores)
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
"$here/../../scripts/eval-six-sets" "$here" --config "$here/no-template-ensemble.json"

#!/usr/bin/env bash
# Issue 36, session 29: the seven benchmark sets (scripts/eval-seven-sets.sh) registered by the
# commit before this change (base/), by this one (climb/: the depth search's climb, the same
# default otherwise), and by this one with 10 instead of 15 iterations at the finest level
# (finest-10/, finest-10.json; stopped after five sets); compare.py prints each set's summary
# and how many poses are the same to the last bit.
# Usage: E_OLD=... results/speed-2026-12-25/run.sh   (E_OLD: register_eval of the commit before)
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
cd "$here/../.."
echo '{}' > "$here/default.json"
E="${E_OLD:?E_OLD names register_eval of the commit before}" scripts/eval-seven-sets.sh "$here/default.json" "$here/base"
scripts/eval-seven-sets.sh "$here/default.json" "$here/climb"
scripts/eval-seven-sets.sh "$here/finest-10/finest-10.json" "$here/finest-10"
python3 "$here/compare.py" "$here/base" "$here/climb" > "$here/summary.txt"
python3 "$here/compare.py" "$here/climb" "$here/finest-10" >> "$here/summary.txt"

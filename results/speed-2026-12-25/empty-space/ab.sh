#!/bin/bash
# The A/B of README.md: one register binary ($BIN) built from skip-empty-ends.patch plus a
# throwaway SKIPMODE switch (none: no occupancy; walkonly: walk, then march every sample; skip),
# the example CT prepared at /tmp/dev.prepared, six eval-dev views twice, modes alternating.
# Usage: BIN=... ab.sh none walkonly skip > ab.txt   (lines: mode, view, [total, set-up, refine] ms)
S=../shared; cd "$(dirname "$0")/../../.."
for round in 1 2; do for c in case000 case001 case002 case003 case004 case005; do for m in "$@"; do
 out=$(SKIPMODE=$m $BIN register --prepared /tmp/dev.prepared --xray $S/eval-dev/$c/image.npy --sdd 1020 --pixel-spacing 1.171875 2>/dev/null)
 echo "$m $c $(echo "$out" | jq -c '[.timings_ms.total, .timings_ms.prepare, .timings_ms.register.refine_ms] | map(round)')"
done; done; done

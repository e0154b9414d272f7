#!/usr/bin/env bash
# Session 30: how many cores one `register --prepared` call keeps busy, 50 ms at a time (perf
# samples at 997 Hz per core, binned), with the stage times it prints and the share of samples
# in the kernel's preparation of fresh pages (init_pages_in_batches).
# Usage: BIN=... PREPARED=... results/speed-2026-12-25/timeline.sh [VIEW] > timeline.txt
set -euo pipefail
cd "$(dirname "$0")/../.."
shared="${SHARED:-../shared}"
view="${1:-case002}"
perf record -q -F 997 -o /tmp/timeline.data "$BIN" register --prepared "$PREPARED" \
  --xray "$shared/eval-dev/$view/image.npy" --sdd 1020 --pixel-spacing 1.171875 2>/dev/null > /tmp/timeline.json
jq -c '.timings_ms | {read, prepare, landmarks: .register.landmarks_ms, refine: .register.refine_ms, check: .register.check_ms, total} | map_values(round)' /tmp/timeline.json
echo "fresh pages: $(perf report -i /tmp/timeline.data --no-children --sort symbol --stdio 2>/dev/null | grep -m1 init_pages_in_batches | awk '{print $1}') of the samples"
perf script -i /tmp/timeline.data -F time 2>/dev/null | python3 -c '
import sys
t = [float(l.strip().rstrip(":")) for l in sys.stdin if l.strip()]
t0 = min(t)
bins = {}
for x in t:
    b = int((x - t0) * 1000 // 50)
    bins[b] = bins.get(b, 0) + 1
for b in sorted(bins):
    print(f"{b * 50:5d} ms  {bins[b] / 50:4.2f} cores")
'

#!/usr/bin/env bash
# Session 30: how much of a `register --prepared` call is the kernel's (fresh pages), call by
# call: wall, user and system seconds (/usr/bin/time) and the stage times (ms) the command
# prints, for the binary BIN on four eval-dev views, three rounds, nothing else running.
# Usage: BIN=... PREPARED=... results/speed-2026-12-25/fresh-pages.sh > fresh-pages.txt
set -euo pipefail
cd "$(dirname "$0")/../.."
shared="${SHARED:-../shared}"
lscpu | grep -m1 "Model name"; echo "cores: $(nproc)"
for round in 1 2 3; do
  for c in case000 case001 case002 case003; do
    /usr/bin/time -f "%e %U %S" -o /tmp/fresh-time "$BIN" register --prepared "$PREPARED" \
      --xray "$shared/eval-dev/$c/image.npy" --sdd 1020 --pixel-spacing 1.171875 2>/dev/null > /tmp/fresh.json
    read -r wall user sys < /tmp/fresh-time
    jq -c --arg c $c --arg w "$wall" --arg u "$user" --arg s "$sys" '{case: $c, wall_s: ($w | tonumber), user_s: ($u | tonumber), sys_s: ($s | tonumber), read: (.timings_ms.read | round), load: (.timings_ms.prepare | round), landmarks: (.timings_ms.register.landmarks_ms | round), refine: (.timings_ms.register.refine_ms | round)}' /tmp/fresh.json
  done
done

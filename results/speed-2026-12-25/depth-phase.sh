#!/usr/bin/env bash
# Issue 36: the depth search's own time (the TRACE lines of a build with a throwaway timer around
# RefineRun::finish's search and check, not committed), old and new binaries alternating on the
# six eval-dev views, three rounds, nothing else running.
# Usage: OLD=... NEW=... PREPARED=dev.prepared depth-phase.sh > depth-phase.txt
set -euo pipefail
shared="${SHARED:-../shared}"
geom=(--sdd 1020 --pixel-spacing 1.171875)
for round in 1 2 3; do
  for c in case000 case001 case002 case003 case004 case005; do
    for run in old new; do
      bin=$OLD; [ $run = new ] && bin=$NEW
      RAYEMB_TRACE=1 "$bin" register --prepared "$PREPARED" --xray "$shared/eval-dev/$c/image.npy" "${geom[@]}" 2>&1 >/dev/null \
        | awk -v c=$c -v r=$run '/TRACE depth/ {d=$3} /TRACE check/ {k=$3} END {print c, r, "depth_ms", d, "check_ms", k}'
    done
  done
done

#!/usr/bin/env bash
# The marcher's render alone at each refinement level (`cargo bench --bench refine`'s
# refine/iteration/render_only), by the bench binary of the commit before (DIR/old) and of this one
# (DIR/new, and DIR/new capped at AVX2 with RAYEMB_SIMD=avx2), ROUNDS rounds, the three in an order
# that rotates from round to round (this machine's speed drifts over minutes). Prints
# "variant bench value unit"; medians.py summarises.
# Usage: DIR=... results/march-avx512-2026-12-25/bench-rounds.sh > bench-rotated.txt
set -euo pipefail
dir="${DIR:?DIR holds old and new, the refine bench binaries}"
vs=(old new new-avx2)
for round in $(seq 0 $((${ROUNDS:-6} - 1))); do
  for i in 0 1 2; do
    v=${vs[$(((i + round) % 3))]}; b=${v%%-*}; env=()
    [ "$v" = new-avx2 ] && env=(RAYEMB_SIMD=avx2)
    env "${env[@]}" "$dir/$b" --bench 'refine/iteration/render_only' --warm-up-time 0.5 --measurement-time 2 2>&1 |
      grep -E "^refine|time:" | paste - - | awk -v v="$v" '{print v, $1, $5, $6}'
  done
done

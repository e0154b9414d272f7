#!/usr/bin/env bash
# Issue 36, session 27: one `rayemb register --prepared` call, process start to JSON, by the
# `rayemb` of the commit before this session (OLD) and by this one (NEW), alternating view by
# view on six eval-dev views (256 px, the default encoder), twice, nothing else running; each
# line has the stage times the command prints (ms) and whether the two binaries' poses agree to
# the last bit.
# Usage: OLD=/tmp/old/rayemb NEW=target/release/rayemb results/speed-2026-12-24/session-27/profile.sh > profile.txt
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
cd "$here/../../.."
shared="${SHARED:-../shared}"
old="${OLD:?the rayemb binary of the commit before}"
new="${NEW:-target/release/rayemb}"
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
geom=(--sdd 1020 --pixel-spacing 1.171875)
lscpu | grep -m1 "Model name"
echo "cores: $(nproc)"
"$new" prepare --ct "$shared/data/cxr.nii.gz" --mask "$shared/data/mask.nii.gz" --xray "$shared/eval-dev/case000/image.npy" \
  "${geom[@]}" --out "$tmp/dev.prepared" > /dev/null 2>&1
for round in 1 2; do
  for c in case000 case001 case002 case003 case004 case005; do
    for run in old new; do
      b=$old; [ $run = new ] && b=$new
      s=$(date +%s.%N)
      "$b" register --prepared "$tmp/dev.prepared" --xray "$shared/eval-dev/$c/image.npy" "${geom[@]}" 2>/dev/null > "$tmp/$run.json"
      wall=$(echo "($(date +%s.%N) - $s) * 1000" | bc)
      jq -c --arg c $c --arg r $run --arg w "$wall" '{case: $c, run: $r, wall_ms: ($w | tonumber | round), total: (.timings_ms.total | round), load: (.timings_ms.prepare | round), read: (.timings_ms.read | round), landmarks: (.timings_ms.register.landmarks_ms | round), refine: (.timings_ms.register.refine_ms | round), check: (.timings_ms.register.check_ms | round), finest_level_starts}' "$tmp/$run.json"
    done
    same=$(jq -s '.[0].world_to_camera == .[1].world_to_camera and .[0].check_drop == .[1].check_drop' "$tmp/old.json" "$tmp/new.json")
    echo "{\"case\": \"$c\", \"same_pose_and_check\": $same}"
  done
done

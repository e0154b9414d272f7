#!/usr/bin/env bash
# Issue 34/36: what the depth search at the working resolution costs a call. One `rayemb
# register --prepared` call, process start to JSON, with the default registration (the depth
# search on) and with no-depth-search.json (the registration before it), one binary, alternating
# view by view on six eval-dev views (256 px, the default encoder), twice, nothing else running;
# each line has the stage times the command prints (ms).
# Usage: results/depth-search-2026-12-24/profile.sh > profile-N.txt   (BIN=... to time another build);
# summarise_profile.py profile-N.txt
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
cd "$here/../.."
shared="${SHARED:-../shared}"
bin="${BIN:-target/release/rayemb}"
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
geom=(--sdd 1020 --pixel-spacing 1.171875)
lscpu | grep -m1 "Model name"
grep -m1 "^model[[:space:]]" /proc/cpuinfo
echo "cores: $(nproc)"
"$bin" prepare --ct "$shared/data/cxr.nii.gz" --mask "$shared/data/mask.nii.gz" --xray "$shared/eval-dev/case000/image.npy" \
  "${geom[@]}" --out "$tmp/dev.prepared" > /dev/null 2>&1
for round in 1 2; do
  for c in case000 case001 case002 case003 case004 case005; do
    for run in before depth; do
      extra=(); [ $run = before ] && extra=(--config "$here/no-depth-search.json")
      s=$(date +%s.%N)
      "$bin" register --prepared "$tmp/dev.prepared" --xray "$shared/eval-dev/$c/image.npy" "${geom[@]}" "${extra[@]}" 2>/dev/null > "$tmp/$run.json"
      wall=$(echo "($(date +%s.%N) - $s) * 1000" | bc)
      jq -c --arg c $c --arg r $run --arg w "$wall" '{case: $c, run: $r, wall_ms: ($w | tonumber | round), total: (.timings_ms.total | round), load: (.timings_ms.prepare | round), read: (.timings_ms.read | round), landmarks: (.timings_ms.register.landmarks_ms | round), refine: (.timings_ms.register.refine_ms | round), check: (.timings_ms.register.check_ms | round), finest_level_starts}' "$tmp/$run.json"
    done
  done
done

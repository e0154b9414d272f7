#!/usr/bin/env bash
# Issue 36: one `rayemb register --prepared` call, process start to JSON, by the binary of the
# commit before this change (OLD) and by this one (NEW), alternating view by view on six eval-dev
# views (256 px, the default encoder), twice, nothing else running. Each line: the stage times the
# command prints (ms), the wall time and the peak resident memory (MB, /usr/bin/time).
# Usage: OLD=... NEW=... results/speed-2026-12-25/profile.sh > profile-N.txt   (NEW defaults to
# target/release/rayemb; CONFIG=file.json adds --config to the new binary's calls, FLAGS=... other
# flags to them, e.g. FLAGS=--newton-finish; PREPARER=old has the old binary make the prepared CT,
# for a new binary whose prepared files the old one cannot read; by default the new one makes it);
# summarise.py profile-N.txt
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
cd "$here/../.."
shared="${SHARED:-../shared}"
old="${OLD:?OLD names the binary of the commit before}"
new="${NEW:-target/release/rayemb}"
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
geom=(--sdd 1020 --pixel-spacing 1.171875)
lscpu | grep -m1 "Model name"
grep -m1 "cpu family" /proc/cpuinfo
grep -m1 "^model[[:space:]]" /proc/cpuinfo
echo "avx512 flags: $(grep -m1 flags /proc/cpuinfo | tr ' ' '\n' | grep -c avx512), cores: $(nproc)"
preparer=$new
[ "${PREPARER:-new}" = old ] && preparer=$old
"$preparer" prepare --ct "$shared/data/cxr.nii.gz" --mask "$shared/data/mask.nii.gz" --xray "$shared/eval-dev/case000/image.npy" \
  "${geom[@]}" --out "$tmp/dev.prepared" > /dev/null 2>&1
for round in 1 2; do
  for c in case000 case001 case002 case003 case004 case005; do
    for run in old new; do
      bin=$old; extra=()
      if [ $run = new ]; then bin=$new; [ -n "${CONFIG:-}" ] && extra=(--config "$CONFIG"); extra+=(${FLAGS:-}); fi
      s=$(date +%s.%N)
      /usr/bin/time -f "%M" -o "$tmp/rss" "$bin" register --prepared "$tmp/dev.prepared" --xray "$shared/eval-dev/$c/image.npy" \
        "${geom[@]}" "${extra[@]}" 2>/dev/null > "$tmp/$run.json"
      wall=$(echo "($(date +%s.%N) - $s) * 1000" | bc)
      jq -c --arg c $c --arg r $run --arg w "$wall" --arg rss "$(tail -1 "$tmp/rss")" '{case: $c, run: $r, wall_ms: ($w | tonumber | round), peak_mb: ($rss | tonumber / 1024 | round), total: (.timings_ms.total | round), load: (.timings_ms.prepare | round), read: (.timings_ms.read | round), landmarks: (.timings_ms.register.landmarks_ms | round), refine: (.timings_ms.register.refine_ms | round), check: (.timings_ms.register.check_ms | round), pose: .world_to_camera}' "$tmp/$run.json"
    done
  done
done

#!/usr/bin/env bash
# Issue 36, session 27: mimalloc's purging of freed memory (the default) against keeping it
# (MIMALLOC_PURGE_DELAY=-1, what `rayemb` sets itself since), and against transparent huge pages
# turned off for the process (prctl PR_SET_THP_DISABLE), `register --prepared` on eval-dev
# views, the variants alternating, nothing else running. allocator-ab-1.txt: four rounds of
# def (default), purge (kept), nothp, both; allocator-ab-3.txt: ten rounds of the binary
# before (u16) and after (keep) the change (both recorded as the variant's name, then the
# timings); profile-keep.txt (profile.sh) is the second batch.
# Usage: BIN=/tmp/old/rayemb PREPARED=/tmp/dev.prepared results/speed-2026-12-24/session-27/allocator-ab.sh
set -euo pipefail
shared="${SHARED:-../shared}"
geom=(--sdd 1020 --pixel-spacing 1.171875)
nothp() { python3 -c 'import ctypes,os,sys; ctypes.CDLL(None).prctl(41,1,0,0,0); os.execv(sys.argv[1], sys.argv[1:])' "$@"; }
for i in 1 2 3 4; do
  for m in def purge nothp both; do
    cmd=("$BIN" register --prepared "$PREPARED" --xray "$shared/eval-dev/case00$i/image.npy" "${geom[@]}")
    case $m in
      def) "${cmd[@]}" ;;
      purge) MIMALLOC_PURGE_DELAY=-1 "${cmd[@]}" ;;
      nothp) nothp "${cmd[@]}" ;;
      both) MIMALLOC_PURGE_DELAY=-1 nothp "${cmd[@]}" ;;
    esac 2>/dev/null | jq -c --arg m $m '.timings_ms | {m: $m, read: (.read|round), prep: (.prepare|round), l: (.register.landmarks_ms|round), r: (.register.refine_ms|round), t: (.total|round)}'
  done
done

#!/usr/bin/env bash
# Per set of a run directory (default: this one): views, median / 25th / 95th percentile mTRE,
# GFR@10mm, share under 2 mm, the views the search over poses ran on (finest_level_starts 3 or
# more: a PnP start and the search's starts) and kept a start of (hypothesis 2), and the median
# time per view with and without the search. Usage: summarise.sh [DIR]
cd "${1:-$(dirname "$0")}"
for f in diffdrr-dev diffdrr-vhf diffdrr-abd phys-dev phys-vhf phys-abd zero-shot-phys-vhf-baseline zero-shot-phys-vhf; do
  [ -f "$f.jsonl" ] || continue
  jq -s -r --arg set "$f" '
    [.[] | select(.case != null and .mtre_mm != null)] as $v
    | (.[] | select(.registered != null) | .registered) as $r
    | def med(a): if (a | length) == 0 then null else (a | sort | .[(length - 1) / 2 | floor]) end;
    def r2: . * 100 | round / 100;
    [$set, ($v | length), ($r.mtre_p50 | r2), ($r.mtre_p25 | r2), ($r.mtre_p95 | r2),
     (($v | map(select(.mtre_mm > 10)) | length) * 100 / ($v | length) | round),
     (($v | map(select(.mtre_mm < 2)) | length) * 100 / ($v | length) | round),
     ($v | map(select(.finest_level_starts >= 3)) | length),
     ($v | map(select(.hypothesis == 2)) | length),
     (med($v | map(select(.finest_level_starts < 3) | .ms)) // "-" | if type == "number" then round else . end),
     (med($v | map(select(.finest_level_starts >= 3) | .ms)) // "-" | if type == "number" then round else . end)]
    | @tsv' "$f.jsonl"
done | (echo -e "set\tviews\tmedian_mm\tp25_mm\tp95_mm\tgfr10_%\tunder2_%\tsearched\tkept\tms_plain\tms_searched"; cat) | column -t

#!/usr/bin/env bash
# Per set: views, median mTRE, GFR@10mm, share under 2 mm, how many views ran the finest
# refinement level on both PnP starts (finest_level_starts 2), and the median time per view with
# one start and with two. Usage: results/hypotheses-2026-12-24/summarise.sh
cd "$(dirname "$0")"
for f in diffdrr-dev diffdrr-vhf diffdrr-abd phys-dev phys-vhf phys-abd; do
  jq -s -r --arg set "$f" '
    [.[] | select(.case != null and .mtre_mm != null)] as $v
    | ($v | map(.mtre_mm) | sort) as $m
    | def med(a): if (a | length) == 0 then null else (a | sort | .[(length - 1) / 2 | floor]) end;
    [$set, ($v | length),
     ($m[($m | length - 1) / 2 | floor] * 100 | round / 100),
     (($v | map(select(.mtre_mm > 10)) | length) * 100 / ($v | length) | round),
     (($v | map(select(.mtre_mm < 2)) | length) * 100 / ($v | length) | round),
     ($v | map(select(.finest_level_starts == 2)) | length),
     (med($v | map(select(.finest_level_starts == 1) | .ms)) // "-" | if type == "number" then round else . end),
     (med($v | map(select(.finest_level_starts == 2) | .ms)) // "-" | if type == "number" then round else . end)]
    | @tsv' "$f.jsonl"
done | (echo -e "set\tviews\tmedian_mm\tgfr10_%\tunder2_%\tboth_starts\tms_one\tms_two"; cat) | column -t

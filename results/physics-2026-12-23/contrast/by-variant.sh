#!/usr/bin/env bash
# per variant: n, median mTRE, GFR10, median PnP, median landmark px
jq -s -r '[.[] | select(.case)] | group_by(.case|sub("-case[0-9]+$";"")) | .[] | (.[0].case|sub("-case[0-9]+$";"")) as $k | (map(.mtre_mm)|sort) as $m | (map(.mtre_pnp_mm)|sort) as $p | (map(.landmark_median_px)|sort) as $l | length as $n |
 "\($k)\tn=\($n)\tmed \(($m[($n-1)/2|floor]+$m[$n/2|floor])/2*100|round/100)\tGFR \((map(select(.mtre_mm>10))|length)*100/$n|round)%\tpnp \(($p[($n-1)/2|floor]+$p[$n/2|floor])/2|round)\tlm \(($l[($n-1)/2|floor]+$l[$n/2|floor])/2|round)"' "$1"

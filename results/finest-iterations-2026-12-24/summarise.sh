#!/usr/bin/env bash
# The finest level in 10 iterations against 15, both on 16-bit voxel codes.
here="$(cd "$(dirname "$0")" && pwd)"
python3 "$here/../restart-2026-12-24/summarise.py" "$here" "finest level in 10 iterations" "$here/../volume-codes-2026-12-24"

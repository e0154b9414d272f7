#!/usr/bin/env bash
# The templates' plus of five shifts against the default nine, both on 16-bit voxel codes.
here="$(cd "$(dirname "$0")" && pwd)"
python3 "$here/../restart-2026-12-24/summarise.py" "$here" "templates with a plus of five" "$here/../volume-codes-2026-12-24"

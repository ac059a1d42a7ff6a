#!/usr/bin/env bash
# A device call carries the working tree (tracked and untracked, not ignored, files) plus its
# `carry` paths, 64 MiB (67.1 MB) in all. With the run archives and the wheels (.whl, ~12 MB) the
# tree can pass that, and no device script reads the archives. So around a device call:
#
#   bash scripts/device_slim.sh          # moves experiments/results/*.txz to build/held_archives
#   ... run(..., carry=[".whl"]) ...
#   bash scripts/device_slim.sh restore  # puts them back
#
# Each prints what the call would carry.
set -euo pipefail
cd "$(dirname "$0")/.."
HOLD=build/held_archives
if [ "${1:-}" = restore ]; then
  if [ -d "$HOLD" ]; then mv "$HOLD"/*.txz experiments/results/ 2>/dev/null || true; fi
else
  mkdir -p "$HOLD"
  mv experiments/results/*.txz "$HOLD"/
fi
git ls-files -z --cached --others --exclude-standard | while IFS= read -r -d '' f; do
  [ -f "$f" ] && stat -c %s "$f"
done | awk -v w="$(du -sb .whl 2>/dev/null | cut -f1)" \
  '{s+=$1} END {printf "a device call now carries %.1f MB (tree) + %.1f MB (.whl) = %.1f MB of 67.1\n", s/1e6, w/1e6, (s+w)/1e6}'

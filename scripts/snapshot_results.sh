#!/usr/bin/env bash
# Copy a sweep's small files (config.json, metrics.jsonl, sweep.json; no checkpoints) into
# results/<name>/ and redraw its figures there: what docs/results.md reports and git keeps.
#   scripts/snapshot_results.sh sweeps/fig3-left
set -euo pipefail
sweep=${1:?usage: scripts/snapshot_results.sh SWEEP_DIR}
dest=results/$(basename "$sweep")
mkdir -p "$dest"
cp "$sweep/sweep.json" "$dest/" 2>/dev/null || true
for run in "$sweep"/*/; do
  [ -f "$run/config.json" ] || continue
  mkdir -p "$dest/$(basename "$run")"
  cp "$run/config.json" "$run/metrics.jsonl" "$dest/$(basename "$run")/"
done
"$(dirname "$0")/../.venv/bin/iu" plot "$dest" --out "$dest/plots"

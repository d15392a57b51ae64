#!/usr/bin/env bash
# Copy a sweep's small files (config.json, metrics.jsonl, sweep.json; no checkpoints) into
# results/ at the sweep's path under sweeps/ (sweeps/default/fig3-left -> results/default/fig3-left;
# a sweep elsewhere -> results/<its name>), redraw its figures there, and tabulate from the
# checkpoints' replay how often each task was rewarded (replay-rewards.md): what
# docs/results.md reports and git keeps.
# Extra run folders (from another sweep) are copied in beside the sweep's own runs, e.g. the
# fixed-schedule 43-task run of fig5-left into the schedule comparison.
#   scripts/snapshot_results.sh sweeps/default/fig3-left
#   scripts/snapshot_results.sh sweeps/paper/fig5-schedules sweeps/paper/fig5-left/k43-fixed-s0
set -euo pipefail
sweep=${1:?usage: scripts/snapshot_results.sh SWEEP_DIR [EXTRA_RUN_DIR...]}
shift
sweep=${sweep%/}
case "$sweep" in
  sweeps/*) dest=results/${sweep#sweeps/} ;;
  *)        dest=results/$(basename "$sweep") ;;
esac
mkdir -p "$dest"
cp "$sweep/sweep.json" "$dest/" 2>/dev/null || true
for run in "$sweep"/*/ "$@"; do
  run=${run%/}
  [ -f "$run/config.json" ] || continue
  mkdir -p "$dest/$(basename "$run")"
  cp "$run/config.json" "$run/metrics.jsonl" "$dest/$(basename "$run")/"
done
root="$(dirname "$0")/.."
"$root/.venv/bin/iu" plot "$dest" --out "$dest/plots"
"$root/.venv/bin/python" "$root/scripts/replay_rewards.py" "$sweep"/*/ "$@" --all-tasks \
  --out "$dest/replay-rewards.md" > /dev/null || echo "no replay-rewards.md: no checkpoint with a replay"

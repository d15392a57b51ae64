#!/usr/bin/env bash
# One run of the learning study (docs/learning.md): a named agent variant on fig3-left (or another
# experiment), one seed, with the study's fixed protocol (evaluated every 10k steps, 50 test
# episodes of the intentional head, 10 of every other head, each also played composed from all the
# heads by its critic every 10 steps, float32, one torch thread). A run folder that exists is
# resumed (and from then on also evaluated composed).
#   scripts/learning_study.sh VARIANT TASKS SEED STEPS [EXPERIMENT [FROM]]   e.g. td3hp-n5-clip 18 0 100000
# FROM (for the variants that change only the agent's losses, "fork" below): a run folder whose
# checkpoint (networks, optimisers, replay, step) and metrics are copied and continued with FROM's
# configuration, only the variant's fork fields changed (its other flags are not applied: pick a
# FROM that ran them) and the autograd learner, which implements those losses; so that the change
# is measured against FROM's own continuation.
# The default agent's runs (variant default, or default-SCHEDULE: following that behaviour schedule)
# go where `iu sweep --experiment EXPERIMENT --precision float32 --out sweeps/default/EXPERIMENT`
# puts the same runs, sweeps/default/<experiment>/k<tasks>-<schedule>-s<seed>, so either command
# continues them; the other variants' to sweeps/learning/<variant>-k<tasks>-s<seed> (another
# experiment than fig3-left: <variant>-<experiment>-k<tasks>-s<seed>). scripts/learning_table.py
# tabulates both.
set -euo pipefail
variant=${1:?usage: scripts/learning_study.sh VARIANT TASKS SEED STEPS [EXPERIMENT]}
tasks=${2:?tasks}; seed=${3:?seed}; steps=${4:?steps}; experiment=${5:-fig3-left}; from=${6:-}
fork=""  # the agent fields (JSON) that a run started from FROM changes
# Every other variant is the paper agent with the changes its name lists.
td3hp="--tau 0.005 --critic-l2 0 --actor-lr 0.001 --critic-lr 0.001"
masked="--agent default --head-inputs task"  # heads that read only their task's objects
segment_preact="$masked --schedule segment --preact-l2 0.01"  # the segment schedule, pre-activation L2 0.01
repeat4="$segment_preact --action-repeat 4"  # fig5-left's agent (docs/results.md)
pad_tasks="near(red,pad);near(blue,pad);near(green,pad);near(red,pad)&near(blue,pad);near(red,pad)&near(green,pad);near(blue,pad)&near(green,pad);gather_to_pad"  # fig5-left's 7 pad tasks
schedule=fixed
sweep_run=""  # the default agent under a schedule: a run of iu sweep's layout
case "$variant" in
  default)               sweep_run=1; flags="--agent default" ;;
  default-random-episode|default-switch-on-success|default-uniform|default-segment|default-adaptive)
                         sweep_run=1; schedule=${variant#default-}; flags="--agent default --schedule $schedule" ;;
  default-rewarded)      flags="--agent default --rewarded-fraction 0.5" ;;
  default-action-l2)     flags="--agent default --action-l2 1" ;;
  default-preact-0.1)    flags="--agent default --preact-l2 0.1" ;;
  default-preact-0.01)   flags="--agent default --preact-l2 0.01" ;;
  default-full-obs)      flags="--agent default --observation full" ;;
  default-observe-red-blue) flags="--agent default --observe red,blue" ;;
  default-task-inputs)   flags="$masked" ;;
  default-task-inputs-segment) flags="$masked --schedule segment" ;;
  default-task-inputs-composed) flags="$masked --schedule composed" ;;
  default-task-inputs-composed-preact-0.01) flags="$masked --schedule composed --preact-l2 0.01" ;;
  default-task-inputs-learned) flags="$masked --schedule learned" ;;
  default-task-inputs-segment-preact-0.01) flags="$segment_preact" ;;
  default-task-inputs-segment-preact-0.01-rewarded) flags="$segment_preact --rewarded-fraction 0.5" ;;
  default-task-inputs-composed-sil-3) flags="$masked --schedule composed --self-imitation 3"
                         fork='{"self_imitation": 3.0}' ;;
  default-task-inputs-composed-preact-0.01-sil-3) flags="$masked --schedule composed --preact-l2 0.01 --self-imitation 3"
                         fork='{"self_imitation": 3.0}' ;;
  default-task-inputs-composed-preact-0.01-hi-5) flags="$masked --schedule composed --preact-l2 0.01 --head-imitation 5"
                         fork='{"head_imitation": 5.0}' ;;
  default-task-inputs-segment-preact-0.01-silmean-1) flags="$segment_preact --self-imitation 1 --self-imitation-baseline mean"
                         fork='{"self_imitation": 1.0, "self_imitation_baseline": "mean"}' ;;
  default-task-inputs-segment-preact-0.01-bestother) flags="$segment_preact --bootstrap best-other-head --bootstrap-heads intentional" ;;
  default-task-inputs-segment-preact-0.01-repeat-2) flags="$segment_preact --action-repeat 2" ;;
  default-task-inputs-segment-preact-0.01-repeat-4) flags="$repeat4" ;;
  default-task-inputs-segment-preact-0.01-repeat-4-ue-2) flags="$repeat4 --update-every 2" ;;
  # the segment schedule over the 7 pad tasks' heads only; -ue-2: one update every 2 decisions;
  # -iw-6: the gather head's loss terms weighed 6 (6 of the 48 weights, near the 7-task stream's 1 of 7)
  default-task-inputs-segment-preact-0.01-repeat-4-pad-behaviour) flags="$repeat4 --behaviour-tasks $pad_tasks" ;;
  default-task-inputs-segment-preact-0.01-repeat-4-pad-behaviour-ue-2) flags="$repeat4 --update-every 2 --behaviour-tasks $pad_tasks" ;;
  default-task-inputs-segment-preact-0.01-repeat-4-pad-behaviour-iw-6) flags="$repeat4 --intentional-weight 6 --behaviour-tasks $pad_tasks" ;;
  default-task-inputs-segment-preact-0.01-repeat-4-pad-behaviour-iw-6-ue-2) flags="$repeat4 --intentional-weight 6 --update-every 2 --behaviour-tasks $pad_tasks" ;;
  default-task-inputs-segment-td3) flags="$masked --schedule segment --twin-critics true --target-noise 0.2 --actor-delay 2" ;;
  default-td3)           flags="--agent default --twin-critics true --target-noise 0.2 --actor-delay 2" ;;
  default-b256)          flags="--agent default --batch-size 256" ;;
  paper)                 flags="--agent paper" ;;
  td3hp)                 flags="--agent paper $td3hp" ;;
  td3hp-n5-clip)         flags="--agent paper $td3hp --n-step 5 --target-clip true" ;;
  td3hp-obsnorm)         flags="--agent paper $td3hp --obs-norm true" ;;
  td3hp-b256)            flags="--agent paper $td3hp --batch-size 256" ;;
  td3hp-td3)             flags="--agent paper $td3hp --twin-critics true --target-noise 0.2 --actor-delay 2" ;;
  *) echo "learning_study.sh: unknown variant $variant" >&2; exit 2 ;;
esac
root="$(cd "$(dirname "$0")/.." && pwd)"
if [ -n "$sweep_run" ]; then
  out="sweeps/default/$experiment/k$tasks-$schedule-s$seed"
else
  name="$variant"; [ "$experiment" = fig3-left ] || name="$variant-$experiment"
  out="sweeps/learning/$name-k$tasks-s$seed"
fi
export OMP_NUM_THREADS=1
if [ -n "$from" ] && [ ! -f "$out/checkpoint.pt" ]; then
  [ -n "$fork" ] || { echo "learning_study.sh: variant $variant cannot start from another run" >&2; exit 2; }
  [ -f "$from/checkpoint.pt" ] || { echo "learning_study.sh: $from has no checkpoint.pt" >&2; exit 2; }
  mkdir -p "$out"
  cp "$from/checkpoint.pt" "$from/metrics.jsonl" "$out/"
  "$root/.venv/bin/python" - "$from" "$out" "$fork" <<'EOF'
import json, sys
source, out, fields = sys.argv[1:]
config = json.load(open(f"{source}/config.json"))
config["agent"].update(json.loads(fields), learner="autograd")
json.dump({**config, "out": out}, open(f"{out}/config.json", "w"), indent=2)
EOF
  echo "$from" > "$out/started_from"
fi
if [ -f "$out/checkpoint.pt" ]; then
  exec "$root/.venv/bin/iu" train --resume "$out" --steps "$steps" --threads 1 --eval-compose 10
fi
# shellcheck disable=SC2086
exec "$root/.venv/bin/iu" train --experiment "$experiment" --tasks "$tasks" --seed "$seed" --steps "$steps" \
  --eval-every 10000 --eval-episodes 10 --eval-episodes-intentional 50 --eval-compose 10 --precision float32 --threads 1 \
  $flags --out "$out"

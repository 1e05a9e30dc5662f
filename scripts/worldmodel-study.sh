#!/usr/bin/env bash
# The world model against "the future equals the present" on held-out episodes (Table 2's
# "Future" instruction), per task, at the `cpu` size of experiments/instructions.toml: the same
# fine-tuning datasets (150 episodes from seed 0 at 64x48), the same `vip worldmodel train`
# settings (2,000 steps, the last 10 episodes held out). Writes OUT/wm-TASK/{quality.json,
# contact_sheet.png}. Usage: scripts/worldmodel-study.sh [VIP_BINARY] [OUT]
set -euo pipefail
vip=${1:-target/release/vip}
out=${2:-out/worldmodel-study}
tasks=${TASKS:-move_box transport_box stack_boxes}
for task in $tasks; do
  data="$out/data/$task"
  "$vip" collect --task "$task" --episodes 150 --seed 0 --image-size 64x48 --out "$data"
  wm="$out/wm-$task"
  if [ ! -f "$wm/run.json" ]; then
    "$vip" worldmodel train --dataset "$data" --out "$wm" --steps 2000 --json > "$wm.train.json"
  fi
  "$vip" worldmodel eval --run "$wm" --json > "$wm/quality.json"
  "$vip" worldmodel eval --run "$wm"
done

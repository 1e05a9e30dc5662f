#!/usr/bin/env bash
# `make demo`: the pipeline as far as it exists, sized for 2 CPU cores (a few minutes).
#   1. the scripted expert's success rates on the three tasks;
#   2. one expert episode per task rendered to a contact sheet (PNG) and a video (MP4);
#   3. a small LeRobot v3.0 dataset collected from the expert, validated;
#   4. sparse point flows extracted from it (KLT) and drawn over an episode.
# Pre-training, fine-tuning, evaluation and the report follow as those stages land.
set -euo pipefail
vip=$1
out=$2
episodes=${DEMO_EPISODES:-30}
collect_episodes=${DEMO_COLLECT_EPISODES:-6}
mkdir -p "$out"

echo "== expert success rates ($episodes episodes per task)"
: > "$out/expert.jsonl"
for task in move_box transport_box stack_boxes; do
    "$vip" sim expert --task "$task" --episodes "$episodes" --json | tail -n 1 | tee -a "$out/expert.jsonl"
done

echo "== rendering one expert episode per task"
for task in move_box transport_box stack_boxes; do
    "$vip" sim render --task "$task" --seed 0 --out "$out/$task.png" --video "$out/$task.mp4"
done

echo "== collecting $collect_episodes move_box demonstrations"
rm -rf "$out/move_box_demos"
"$vip" collect --task move_box --episodes "$collect_episodes" --out "$out/move_box_demos"
"$vip" dataset check "$out/move_box_demos"

echo "== extracting point flows (KLT)"
"$vip" flows --dataset "$out/move_box_demos" --tracker klt
"$vip" flows viz --dataset "$out/move_box_demos" --episode 0 --out "$out/flows_episode0.png"

echo
echo "demo outputs in $out/:"
echo "  expert.jsonl                     expert success rates"
echo "  <task>.png, <task>.mp4           the four cameras, one expert episode per task"
echo "  move_box_demos/                  LeRobot v3.0 dataset (+ flows/ sidecar)"
echo "  flows_episode0.png               moving-point flows drawn over episode 0"

#!/usr/bin/env bash
# `make demo`: what the pipeline has so far. A scripted-expert episode of each task rendered
# to a contact sheet (PNG) and a video (MP4), and the expert's success rates.
set -euo pipefail
vip=$1
out=$2
mkdir -p "$out"
episodes=${DEMO_EPISODES:-30}
for task in move_box transport_box stack_boxes; do
    "$vip" sim render --task "$task" --seed 0 --out "$out/$task.png" --video "$out/$task.mp4"
done
: > "$out/expert.jsonl"
for task in move_box transport_box stack_boxes; do
    "$vip" sim expert --task "$task" --episodes "$episodes" --json | tail -n 1 | tee -a "$out/expert.jsonl"
done
echo
echo "demo outputs in $out/: contact sheets and videos per task, expert success rates in expert.jsonl"

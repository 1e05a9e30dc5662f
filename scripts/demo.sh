#!/usr/bin/env bash
# `make demo`: the whole pipeline, sized for 2 CPU cores.
#   1. the scripted expert's success rates on the three tasks, and one rendered episode per task;
#   2. `vip experiment --spec experiments/demo.toml`: collect a pre-training set (with KLT
#      point flows) and a move_box fine-tuning set, pre-train virt-small with VIP, fine-tune it
#      with the target crop, evaluate it on move_box, write report.md with charts.
# Re-running resumes: finished stages are skipped.
set -euo pipefail
vip=$1
out=$2
episodes=${DEMO_EXPERT_EPISODES:-20}
mkdir -p "$out"
start=$(date +%s)

echo "== expert success rates ($episodes episodes per task)"
: > "$out/expert.jsonl"
for task in move_box transport_box stack_boxes; do
    "$vip" sim expert --task "$task" --episodes "$episodes" --json | tail -n 1 | tee -a "$out/expert.jsonl"
done
for task in move_box transport_box stack_boxes; do
    [ -f "$out/$task.png" ] || "$vip" sim render --task "$task" --seed 0 --out "$out/$task.png" --video "$out/$task.mp4"
done

echo "== VIP pipeline: collect -> flows -> pre-train -> fine-tune -> evaluate -> report"
"$vip" experiment --spec experiments/demo.toml --size cpu --out "$out/experiment"

echo
echo "demo finished in $(( $(date +%s) - start )) s; outputs in $out/:"
echo "  experiment/report.md             success rate, the paper's number, charts"
echo "  experiment/evals/*/videos/       evaluation episodes with the instruction crop drawn"
echo "  experiment/runs/*/curves.png     training curves"
echo "  experiment/commands.sh           every stage as a vip command"
echo "  expert.jsonl, <task>.png/.mp4    the scripted expert"

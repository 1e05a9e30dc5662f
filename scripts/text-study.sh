#!/usr/bin/env bash
# The text-instruction study of docs/results.md (the paper's Table 2 "Text" row, at the CPU
# size): does a VIRT told the task in words pick the right box among several, as one shown the
# target's crop does?
#   scripts/text-study.sh target/release/vip out/text-study
# Settings fixed before any result was seen: transport_box (five boxes, one named), the paper's
# 100 expert episodes, virt-small from scratch (no pre-training: both arms alike, so the
# instruction is the only difference) with the cpu spec's inputs, 3,000 steps, evaluated on the
# same 40 held-out episodes (seeds from 200000, away from the experiments'). Arms:
#   crop  the target's crop (the default instruction);
#   text  the episode's task string as an all-MiniLM-L6-v2 embedding (`--instruction text`).
# Every stage resumes or is skipped when its output exists. Prints each arm's success line, then
# draws both policies' attention at the first evaluation episode (docs/images).
set -euo pipefail
vip=${1:-target/release/vip}
out=${2:-out/text-study}
mkdir -p "$out"
ds="$out/transport_box-100"
[ -f "$ds/meta/info.json" ] ||
    "$vip" collect --task transport_box --episodes 100 --seed 0 --image-size 64x48 --out "$ds"

common=(--preset virt-small --batch-size 32 --lr 5e-4 --chunk 16 --image-size 56x42 --history 1
        --proprio-noise 0.5 --checkpoint-every 1000 --seed 0 --steps 3000)
for arm in crop text; do
    run="$out/runs/$arm"
    if [ -f "$run/run.json" ]; then
        "$vip" finetune --resume --out "$run"
    else
        "$vip" finetune --from-scratch --dataset "$ds" --out "$run" --instruction "$arm" "${common[@]}"
    fi
    [ -f "$out/evals/$arm/eval.json" ] ||
        "$vip" eval --checkpoint "$run" --task transport_box --episodes 40 --seed 200000 \
            --out "$out/evals/$arm"
done
for arm in crop text; do
    echo "$arm: $(grep -h -A2 '^| success rate' "$out/evals/$arm/eval.md" | tail -n 1)"
done
"$vip" viz attention --checkpoint "$out/runs/text" --checkpoint "$out/runs/crop" --seed 200000 \
    --out "$out/attention_transport_box.png"

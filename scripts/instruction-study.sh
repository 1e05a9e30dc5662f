#!/usr/bin/env bash
# The instruction study of docs/results.md (the paper's Table 2 "Text" and "Future" rows and
# Fig. 1, at the CPU size): does a VIRT told the task in words, or shown a world model's future
# frame, pick the right box among several as one shown the target's crop does?
#   scripts/instruction-study.sh target/release/vip out/instruction-study
# Settings fixed before any result was seen: transport_box (five boxes, one to move), the
# paper's 100 expert episodes (seed 0, 64x48), virt-small from scratch (no pre-training: every
# arm alike, so the instruction is the only difference) with the cpu spec's inputs, 3,000 steps,
# evaluated on the same 40 held-out episodes (seeds from 200000, away from the experiments').
# The world model: `vip worldmodel train` defaults (2,000 steps at batch 16, K = 30, the front
# camera, the last 10 episodes held out and judged by `vip worldmodel eval`). Arms:
#   crop           the target's crop (the default instruction);
#   text           the episode's task string as an all-MiniLM-L6-v2 embedding;
#   future         a policy fine-tuned on true future frames, shown the world model's;
#   future-oracle  the same policy shown the scripted expert's true future frames.
# Every stage resumes or is skipped when its output exists. Prints the world model's quality and
# each arm's success line, then draws the text and crop policies' attention at the first
# evaluation episode (docs/images).
set -euo pipefail
vip=${1:-target/release/vip}
out=${2:-out/instruction-study}
mkdir -p "$out"
ds="$out/transport_box-100"
[ -f "$ds/meta/info.json" ] ||
    "$vip" collect --task transport_box --episodes 100 --seed 0 --image-size 64x48 --out "$ds"
wm="$out/runs/worldmodel"
[ -f "$wm/run.json" ] || "$vip" worldmodel train --dataset "$ds" --out "$wm"
"$vip" worldmodel eval --run "$wm" --json > "$out/worldmodel-quality.json"

common=(--preset virt-small --batch-size 32 --lr 5e-4 --chunk 16 --image-size 56x42 --history 1
        --proprio-noise 0.5 --checkpoint-every 1000 --seed 0 --steps 3000)
for policy in crop text future; do
    run="$out/runs/$policy"
    if [ -f "$run/run.json" ]; then
        "$vip" finetune --resume --out "$run"
    else
        "$vip" finetune --from-scratch --dataset "$ds" --out "$run" --instruction "$policy" "${common[@]}"
    fi
done
evaluate() { # ARM POLICY [vip eval flags]
    local arm=$1 policy=$2
    shift 2
    [ -f "$out/evals/$arm/eval.json" ] ||
        "$vip" eval --checkpoint "$out/runs/$policy" --task transport_box --episodes 40 \
            --seed 200000 --out "$out/evals/$arm" "$@"
}
evaluate crop crop
evaluate text text
evaluate future future --instruction future --world-model "$wm"
evaluate future-oracle future --instruction future-oracle
"$vip" worldmodel eval --run "$wm"
for arm in crop text future future-oracle; do
    echo "$arm: $(grep -h -A2 '^| success rate' "$out/evals/$arm/eval.md" | tail -n 1)"
done
"$vip" viz attention --checkpoint "$out/runs/text" --checkpoint "$out/runs/crop" --seed 200000 \
    --out "$out/attention_transport_box.png"

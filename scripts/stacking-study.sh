#!/usr/bin/env bash
# The stacking study of docs/results.md: what a CPU-sized VIRT learns of stack_boxes, stage by
# stage, when the next object comes from outside the policy (`vip eval`'s default rule).
#   scripts/stacking-study.sh target/release/vip out/stacking
# Two settings, fixed before any result was seen, trained from scratch on the same 100 expert
# episodes (the paper's count) and evaluated on the same 40 held-out episodes. The study's
# evaluation seeds start at 200000, away from the experiments' (100000 on), so choosing a setting
# here does not look at the episodes that `vip experiment` reports:
#   A  today's cpu spec: cameras front,left at 56x42, instruction crop 28x28, 4,000 steps;
#   B  sees more: cameras front,hand at 84x56, instruction crop 42x42, 6,000 steps.
# Each checkpoint is evaluated with the rule and with its own stage head.
# Every stage resumes or is skipped when its output exists. Prints each evaluation's
# "episodes by final staged reward" line (1: A in the container, 2: B in too, 3: B on A).
set -euo pipefail
vip=${1:-target/release/vip}
out=${2:-out/stacking}
mkdir -p "$out"
ds="$out/stack_boxes-100"
"$vip" collect --task stack_boxes --episodes 100 --seed 0 --image-size 112x84 --out "$ds"

common=(--preset virt-small --batch-size 32 --lr 5e-4 --chunk 16 --history 1
        --proprio-noise 0.5 --checkpoint-every 1000 --seed 0)
train() { # name, extra flags...
    local run="$out/runs/$1"
    shift
    if [ -f "$run/run.json" ]; then
        "$vip" finetune --resume --out "$run"
    else
        "$vip" finetune --from-scratch --dataset "$ds" --out "$run" "${common[@]}" "$@"
    fi
}
train A --cameras front,left --image-size 56x42 --instruction-size 28x28 --steps 4000
train B --cameras front,hand --image-size 84x56 --instruction-size 42x42 --steps 6000

# Each checkpoint with the rule and with its own stage head (the previous default).
for run in A B; do
    for source in rule head; do
        eval_dir="$out/evals/$run"
        [ "$source" = rule ] || eval_dir="$eval_dir-$source"
        [ -f "$eval_dir/eval.json" ] ||
            "$vip" eval --checkpoint "$out/runs/$run" --task stack_boxes --episodes 40 --seed 200000 \
                --stage-source "$source" --out "$eval_dir"
        echo "$run, $source: $(grep -h 'Episodes by final staged reward' "$eval_dir/eval.md")"
    done
done

#!/usr/bin/env bash
# Data preparation across a Slurm cluster: each array task collects its own episodes (disjoint
# seeds) into its own dataset and extracts that dataset's flows; training then reads them all.
#
#   sbatch --array=0-15 scripts/slurm/prepare.sbatch            # 16 tasks
#   vip pretrain $(for d in data/pretrain_mix/part_*; do echo --dataset $d; done) --out runs/pt
#
# Flows of one big shared dataset can be split the same way instead (episodes I mod N):
#   vip flows --dataset data/big --shard "$SLURM_ARRAY_TASK_ID/$SLURM_ARRAY_TASK_COUNT"
# A requeued task is safe: collection writes .part_NNN.partial and renames it when done (the same
# command on a finished part has nothing to do), and flows skip the episodes that have them.
#SBATCH --job-name=vip-prepare
#SBATCH --cpus-per-task=8
#SBATCH --mem=16G
#SBATCH --time=04:00:00
#SBATCH --output=logs/vip-prepare-%A_%a.log
set -euo pipefail
VIP=${VIP:-target/release/vip}
TASK=${TASK:-pretrain_mix}
EPISODES=${EPISODES:-250}        # per array task
SEED0=${SEED0:-0}
OUT=${OUT:-data/$TASK}
i=${SLURM_ARRAY_TASK_ID:?run under sbatch --array}
part="$OUT/part_$(printf %03d "$i")"
mkdir -p "$OUT" logs
rm -rf "$OUT/.part_$(printf %03d "$i").partial" # a killed collection starts again
"$VIP" collect --task "$TASK" --episodes "$EPISODES" --seed $((SEED0 + i * EPISODES)) --out "$part"
"$VIP" flows --dataset "$part" --workers "${SLURM_CPUS_PER_TASK:-8}"

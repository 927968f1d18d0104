#!/usr/bin/env bash
# Bake a dialogue script on a Slurm cluster: one array task per shard, each baking its own
# balanced share of the lines into a shared folder. Submit with
#   sbatch docs/bake-slurm.sh
# and when every task has finished, join the shards:
#   persona-gestor bake --merge --out "$OUT"
# Not run by CI.
#SBATCH --job-name=persona-gestor-bake
#SBATCH --array=0-7
#SBATCH --cpus-per-task=2
#SBATCH --mem=2G
#SBATCH --time=04:00:00
set -euo pipefail
LINES=${LINES:-$HOME/game/assets/lines}
OUT=${OUT:-$HOME/game/assets/bake}
CHECKPOINT=${CHECKPOINT:-$HOME/models/persona_gestor_demo.safetensors}
# SLURM_ARRAY_TASK_ID, SLURM_ARRAY_TASK_COUNT and SLURM_ARRAY_TASK_MIN pick the shard.
exec persona-gestor bake "$LINES" --out "$OUT" --checkpoint "$CHECKPOINT" --asset-root "$(dirname "$LINES")"

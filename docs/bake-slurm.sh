#!/usr/bin/env bash
# Bake a dialogue script on a Slurm cluster: one array task per shard, each baking its own
# balanced share of the lines into a shared folder. Submit with
#   sbatch docs/bake-slurm.sh
# and when every task has finished, join the shards:
#   persona-gestor bake --merge --out "$OUT"
# The merge reports any line that no task baked (and exits non-zero).
#
# Each task finds its shard from SLURM_ARRAY_TASK_ID, _MIN, _STEP and _COUNT. Array forms
# (tried on Slurm 22.05, tools/slurm_bake_check.sh, which CI runs on a one-node Slurm):
#   --array=0-7, 3-10, 0-7%2       a range (any start, any throttle): works
#   --array=0-14:2, 3-9:3          a stepped range: works (task 3 + 3k is shard k)
#   --array=0,1,2                  a list of consecutive ids: works (Slurm sees a range)
#   --array=1,3,5, 1,4,5, 0-3,5-7  any other list: refused by every task before it bakes.
#   --array=0-4:2,7                Slurm gives a list step 1 (0-4:2,7 got step 2) and its last
#                                  id as max, which is not min + (count - 1) * step, so each
#                                  task fails with a message that names --shard. Give the
#                                  array as a range, or pass each task its shard
#                                  (--shard INDEX/COUNT).
# A one-task array (--array=5) bakes everything into manifest.json: nothing to merge.
#SBATCH --job-name=persona-gestor-bake
#SBATCH --array=0-7
#SBATCH --cpus-per-task=2
#SBATCH --mem=2G
#SBATCH --time=04:00:00
set -euo pipefail
LINES=${LINES:-$HOME/game/assets/lines}
OUT=${OUT:-$HOME/game/assets/bake}
# Set but empty: the demo checkpoint of the clone the binary was built in (assets/demo).
CHECKPOINT=${CHECKPOINT-$HOME/models/persona_gestor_demo.safetensors}
ckpt=()
[ -n "$CHECKPOINT" ] && ckpt=(--checkpoint "$CHECKPOINT")
exec persona-gestor bake "$LINES" --out "$OUT" "${ckpt[@]}" --asset-root "$(dirname "$LINES")"

#!/usr/bin/env bash
# Runs docs/bake-slurm.sh for real on a one-node Slurm started here, on localhost, and checks
# that the merged bake is the single-machine bake of the same lines.
#
#   tools/slurm_bake_check.sh [PERSONA_GESTOR]        (or PG=... tools/slurm_bake_check.sh)
#
# PERSONA_GESTOR is the CLI binary (default target/debug/persona-gestor). Needs root and the
# Debian packages slurm-wlm and munge (apt-get install -y slurm-wlm munge); everything it
# starts (munged, slurmctld, slurmd) lives in a temporary folder, on its own ports, and is
# stopped on exit. KEEP=1 keeps the folder (logs, bakes, each task's output) for a look.
#
# For each array form it submits the Slurm script over assets/lines, waits, runs
# `persona-gestor bake --merge` and compares:
#   --array=0-1     a range              must merge to the single bake
#   --array=0-2:2   a stepped range      must merge to the single bake (tasks 0 and 2)
#   --array=3-9:3   stepped, not from 0  must merge to the single bake (tasks 3, 6 and 9)
#   --array=1,3,5   a list               must be refused by every task: Slurm (22.05) gives a
#   --array=1,4,5   a list                 list step 1 and its last id as max, which is off the
#                                          range min + (count - 1) * step, so each task fails
#                                          naming --shard before baking anything
# "The same bake" means: the same files in the output folder, byte for byte, apart from the
# shard manifests (manifest.shard-*-of-*.json): the merged manifest.json (its model hashes,
# expected ids, and every line's seed, steps, frames, cache key and file names) and every
# line's .glb and .bvh. For a refused form, every task must fail naming --shard and no line
# file may be written. Each task's SLURM_ARRAY_* environment is printed.
# FORMS="0-7:same 0-14:2:same 0-4:2,7:refused" runs other forms (each: --array, then what it
# must give). CHECKPOINT=path bakes with that checkpoint; unset or empty, the bundled one.
set -euo pipefail
cd "$(dirname "$0")/.."
repo=$PWD
PG=${1:-${PG:-target/debug/persona-gestor}}
[ -x "$PG" ] || { echo "slurm_bake_check: no persona-gestor binary at $PG (pass its path)" >&2; exit 2; }
PG=$(realpath "$PG")
for tool in munged slurmctld slurmd sbatch sinfo scancel; do
  command -v "$tool" >/dev/null || { echo "slurm_bake_check: $tool missing: apt-get install -y slurm-wlm munge" >&2; exit 2; }
done
[ "$(id -u)" = 0 ] || { echo "slurm_bake_check: run as root (it starts slurmd)" >&2; exit 2; }

work=$(mktemp -d /tmp/slurm-bake-check.XXXXXX)
pids=()
jobs_submitted=()
# shellcheck disable=SC2317 # run by the trap
cleanup() {
  local rc=$?
  set +e
  for j in "${jobs_submitted[@]}"; do scancel "$j" 2>/dev/null; done
  # slurmd first (it ends its steps), then the controller, then munge.
  for ((i = ${#pids[@]} - 1; i >= 0; i--)); do
    kill "${pids[i]}" 2>/dev/null
    wait "${pids[i]}" 2>/dev/null
  done
  if [ "$rc" != 0 ]; then
    for log in "$work"/slurmctld.log "$work"/slurmd.log; do
      [ -f "$log" ] && { echo "--- tail of $log"; tail -n 20 "$log"; }
    done
  fi
  if [ "${KEEP:-0}" = 1 ]; then echo "kept $work"; else rm -rf "$work"; fi
  exit "$rc"
}
trap cleanup EXIT
trap 'exit 130' INT TERM
start=$SECONDS
say() { printf '[%4ds] %s\n' "$((SECONDS - start))" "$*"; }

# munge: a fresh key and socket of our own.
mkdir -m 755 "$work/munge"
dd if=/dev/urandom of="$work/munge/munge.key" bs=1024 count=1 status=none
chmod 400 "$work/munge/munge.key"
socket=$work/munge/munge.socket
munged --foreground --force --key-file="$work/munge/munge.key" --socket="$socket" \
  --pid-file="$work/munge/munged.pid" --log-file="$work/munge/munged.log" --seed-file="$work/munge/munged.seed" \
  >"$work/munge/munged.out" 2>&1 &
pids+=($!)
for _ in $(seq 50); do [ -S "$socket" ] && break; sleep 0.1; done
[ -S "$socket" ] || { echo "munged did not start:"; cat "$work/munge/munged.log"; exit 1; }

# One node: this machine, as slurmd sees it (its hostname, CPUs and memory).
node=$(slurmd -C | head -n 1)
name=$(sed -n 's/^NodeName=\([^ ]*\).*/\1/p' <<<"$node")
# Two free ports for slurmctld and slurmd (a Slurm of the machine's own keeps 6817 and 6818).
listening() { (exec 3<>"/dev/tcp/127.0.0.1/$1") 2>/dev/null; }
port=${SLURM_CHECK_PORT:-16817}
while listening "$port" || listening "$((port + 1))"; do port=$((port + 2)); done
mkdir -p "$work/state" "$work/spool/$name"
cat >"$work/slurm.conf" <<EOF
ClusterName=pgcheck
SlurmctldHost=$name(127.0.0.1)
SlurmctldPort=$port
SlurmdPort=$((port + 1))
SlurmUser=root
SlurmdUser=root
AuthType=auth/munge
CredType=cred/munge
AuthInfo=socket=$socket
StateSaveLocation=$work/state
SlurmdSpoolDir=$work/spool/%n
SlurmctldPidFile=$work/slurmctld.pid
SlurmdPidFile=$work/slurmd.pid
SlurmctldLogFile=$work/slurmctld.log
SlurmdLogFile=$work/slurmd.log
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
JobCompType=jobcomp/none
MpiDefault=none
MailProg=/bin/true
SchedulerType=sched/backfill
SelectType=select/cons_tres
SelectTypeParameters=CR_CPU
ReturnToService=2
$node NodeAddr=127.0.0.1 State=UNKNOWN
PartitionName=check Nodes=$name Default=YES MaxTime=INFINITE State=UP
EOF
export SLURM_CONF=$work/slurm.conf
slurmctld -D -i -f "$SLURM_CONF" >"$work/slurmctld.out" 2>&1 &
pids+=($!)
slurmd -D -N "$name" -f "$SLURM_CONF" >"$work/slurmd.out" 2>&1 &
pids+=($!)
for _ in $(seq 60); do
  state=$(sinfo -h -n "$name" -o %T 2>/dev/null || true)
  [ "$state" = idle ] && break
  sleep 0.5
done
[ "$state" = idle ] || { echo "the node is not idle (state: ${state:-none})"; exit 1; }
say "one-node Slurm up: $node"

# The CLI the Slurm script execs, on PATH: it prints the array's environment, then runs.
mkdir "$work/bin"
cat >"$work/bin/persona-gestor" <<EOF
#!/usr/bin/env bash
echo "task env: \$(env | grep '^SLURM_ARRAY_' | sort | tr '\n' ' ')" >&2
exec "$PG" "\$@"
EOF
chmod +x "$work/bin/persona-gestor"
export PATH=$work/bin:$PATH

lines=$repo/assets/lines
# Empty: the checkpoint bundled with the binary's build (as `bake` without --checkpoint).
export CHECKPOINT=${CHECKPOINT-}
ckpt=()
[ -n "$CHECKPOINT" ] && ckpt=(--checkpoint "$CHECKPOINT")
"$PG" bake "$lines" --out "$work/single" "${ckpt[@]}" --asset-root "$(dirname "$lines")" 2>"$work/single.log" \
  || { cat "$work/single.log"; exit 1; }
say "single-machine bake: $(find "$work/single" -type f | wc -l) files"

same_bake() { # merged folder vs the single bake: the same files, byte for byte
  local a=$work/single b=$1
  diff <(cd "$a" && find . -type f | sort) <(cd "$b" && find . -type f ! -name 'manifest.shard-*' | sort) || return 1
  part_of_single "$b"
}
part_of_single() { # every line file in the folder is the single bake's
  local a=$work/single b=$1
  (cd "$b" && find . -type f ! -name 'manifest*.json' -print0) | while IFS= read -r -d '' f; do
    cmp -s "$a/$f" "$b/$f" || { echo "  differs from the single bake: $f"; return 1; }
  done
}

failed=0
# array form, expectation (same | refused)
for form in ${FORMS:-0-1:same 0-2:2:same 3-9:3:same 1,3,5:refused 1,4,5:refused}; do
  array=${form%:*}
  expect=${form##*:}
  tag=${array//[,:%]/_}
  out=$work/bake_$tag
  # One CPU a task (the script asks for 2), so the tasks run side by side on a small CI node.
  job=$(sbatch --parsable --array="$array" --cpus-per-task=1 --output="$work/task_${tag}_%a.out" \
    --export=ALL,LINES="$lines",OUT="$out" docs/bake-slurm.sh)
  jobs_submitted+=("$job")
  # Wait for every task to leave the queue.
  for _ in $(seq 600); do
    [ -z "$(squeue -h -j "$job" -o %i 2>/dev/null)" ] && break
    sleep 0.5
  done
  [ -z "$(squeue -h -j "$job" -o %i 2>/dev/null)" ] || { say "--array=$array: job $job still queued"; failed=1; continue; }
  say "--array=$array: job $job finished"
  for f in "$work"/task_"${tag}"_*.out; do
    id=${f##*_}
    id=${id%.out}
    echo "  task $id: $(grep -m1 '^task env:' "$f" | sed 's/^task env: //')"
    grep -v '^task env:' "$f" | grep -E 'ERROR|Error|error|refus|shard' | sed 's/^/    /' | head -n 3 || true
  done
  merge=$("$PG" bake --merge --out "$out" 2>&1) && merged=1 || merged=0
  echo "  merge: $(grep -v '^$' <<<"$merge" | tail -n 1)"
  case $expect in
    same)
      if [ "$merged" = 1 ] && same_bake "$out"; then
        say "--array=$array: OK, the merged bake is the single-machine bake, byte for byte"
      else
        say "--array=$array: FAIL, the merged bake is not the single-machine bake"
        failed=1
      fi
      ;;
    refused)
      every_task_refused=1
      for f in "$work"/task_"${tag}"_*.out; do grep -q -- '--shard' "$f" || every_task_refused=0; done
      written=0
      [ -d "$out" ] && written=$(find "$out" -type f ! -name 'manifest*.json' | wc -l)
      if [ "$merged" = 0 ] && [ "$every_task_refused" = 1 ] && [ "$written" = 0 ]; then
        say "--array=$array: OK, refused by every task (each names --shard; nothing baked)"
      else
        say "--array=$array: FAIL, expected every task to refuse naming --shard and no line baked ($written files)"
        failed=1
      fi
      ;;
  esac
done
say "done"
exit "$failed"

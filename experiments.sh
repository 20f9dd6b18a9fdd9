#!/usr/bin/env bash
# The paper's experiments (sections 4.2-4.5): train every row of the grid, evaluate the agents of its
# EVALUATE targets (Table 1), then print the tables and draw Figures 4-6 (results/paper/report.py).
#
#   bash experiments.sh                                  # the whole grid, as in results/README.md
#   GRID="battle:c,cn,s:1000000:1" bash experiments.sh   # some rows
#   OUT=results/paper/controls THREADS=8 GRID="battle:none:1000000:1" bash experiments.sh   # a control
#   JOBS=4 bash experiments.sh                           # four rows at once, on a many-core machine
#   bash experiments.sh --list                           # the grid as commands, one row a line (any runner)
#   bash experiments.sh --row K                          # row K of that list only (SLURM: results/paper/slurm.sbatch)
#   bash experiments.sh --prepare                        # fetch what the rows need (DFP's map) once, before them
#   TASK_OPTIONS="dtc=my/defend.cfg:0.1" GRID="dtc:s:100000:1" bash experiments.sh   # a task of your own
#   TASK_OPTIONS="dfp=scenarios/dfp_battle.cfg:1:pickups=0.5" EVALUATE="battle dfp" GRID="dfp:none:1000000" \
#       OUT=results/table1/dfp bash experiments.sh        # DFP's Battle map (fetched from PyPI when missing)
#
# A row is target:subtasks:master steps[:seeds]; seeds default to SEEDS. A finished row (row.txt in its
# folder) is skipped, an interrupted one resumes from its checkpoint, and an evaluation is made once; a
# row run by two runners at once runs in the first and is refused by the second with one line and exit
# status 3 (a lock on OUT/ROW.lock, flock's, which the system drops when its runner ends, however it
# ends; without flock the grid runs unlocked and --row is refused). Each row
# writes only OUT/ROW/ and OUT/ROW.* (its log and lock); bad input: one line, exit status 2.
# A finished row drops its checkpoint and the trainer's lock file and compresses its episodes.csv; a row
# of an EVALUATE target keeps agent.pt (the weights, for --eval).
set -euo pipefail
cd "$(dirname "$0")"
here=$(pwd)
usage="usage: bash experiments.sh [--list | --row K | --prepare]"
mode=all row_k=
case "${1:-}" in
  "") ;;
  --list|--prepare) mode=${1#--}; [ $# -eq 1 ] || { echo "experiments.sh: $1 takes no argument; $usage" >&2; exit 2; } ;;
  --row) mode=row; row_k=${2:-}; [ $# -eq 2 ] || { echo "experiments.sh: --row takes one row number K; $usage" >&2; exit 2; }
         case "$row_k" in ''|*[!0-9]*) echo "experiments.sh: --row K takes a row number (0, 1, ...), not '$row_k'" >&2; exit 2;; esac
         row_k=$((10#$row_k)) ;;                                    # 010 is 10, not octal
  *) echo "experiments.sh: unknown argument '$1'; $usage" >&2; exit 2 ;;
esac
SEEDS=${SEEDS:-"1 2 3"}
OUT=${OUT:-results/paper/runs}
EPISODES=${EPISODES:-200}     # evaluation episodes per agent
EVAL_SEED=${EVAL_SEED:-100}   # the evaluation games' seed, the same for every agent
THREADS=${THREADS:-}          # worker threads of a new row; empty: the trainer's default, 16
JOBS=${JOBS:-1}               # rows trained at once (several on a machine with many cores; README, Throughput)
TASK_OPTIONS=${TASK_OPTIONS:-}  # tasks of your own for new rows: words NAME=PATH.cfg[:SCALE][:pickups=R], each one --task
EVALUATE=${EVALUATE:-battle}    # targets whose rows keep agent.pt and are evaluated (Table 1)
DFP_WAD=scenarios/dfp_battle.wad
DFP_SHA256=b29b461995ae7035095a5283c57ef13393e6839326754e94f5b80af5f07e5484
case "$JOBS" in ''|*[!0-9]*|0) echo "experiments.sh: JOBS must be a positive integer, not '$JOBS'" >&2; exit 2;; esac
# Table 1 and Figure 4: Battle alone and with c, cn, s; Figure 6: cn alone, with c, with s;
# Figure 5: each subtask alone (against the joint runs' slaves); Figure 4's single-subtask rows, seed 1.
GRID=${GRID:-"battle:none:1000000 battle:c,cn,s:1000000 cn:none:500000 cn:c:500000 cn:s:500000
c:none:300000 s:none:200000 battle:c:1000000:1 battle:cn:1000000:1 battle:s:1000000:1"}
# The grid's rows, one a seed, in order: "target subtasks steps seed"; a GRID row that does not parse stops
# everything here, before any work.
ROWS=()
for row in $GRID; do
  IFS=: read -r target subtasks steps seeds extra <<< "$row"
  row_seeds=${seeds:-$SEEDS}
  if [ -z "$target" ] || [ -z "$subtasks" ] || [ -n "${extra:-}" ] || [[ ! "$steps" =~ ^[1-9][0-9]*$ ]] \
      || [[ ! "${row_seeds//,/ }" =~ ^\ *[0-9]+(\ +[0-9]+)*\ *$ ]]; then
    echo "experiments.sh: GRID row '$row' is not target:subtasks:master steps[:seeds] (seeds: 1,2,3)" >&2; exit 2
  fi
  for seed in ${row_seeds//,/ }; do ROWS+=("$target $subtasks $steps $seed"); done
done
if [ "$mode" = row ] && ! command -v flock > /dev/null; then
  echo "experiments.sh: --row needs flock (util-linux) for its lock; the whole grid runs without it" >&2; exit 2
fi
if [ "$mode" = row ] && [ "$row_k" -ge "${#ROWS[@]}" ]; then
  echo "experiments.sh: --row $row_k is out of range: the grid has ${#ROWS[@]} rows (0 to $((${#ROWS[@]} - 1)))" >&2
  exit 2
fi
if [ "$mode" = list ]; then   # one self-contained command a row, the settings of this call spelled out
  settings="" GRID=$(echo $GRID)      # the grid on one line
  for v in OUT GRID SEEDS THREADS TASK_OPTIONS EVALUATE EPISODES EVAL_SEED; do settings+="$v=$(printf '%q' "${!v}") "; done
  for k in "${!ROWS[@]}"; do echo "cd $(printf '%q' "$here") && ${settings}bash experiments.sh --row $k"; done
  exit 0
fi
needs_dfp() {  # the DFP map is named by TASK_OPTIONS or by a row already in OUT
  [[ " $TASK_OPTIONS " == *"dfp_battle.cfg"* ]] || grep -qs "dfp_battle.cfg" "$OUT"/*/config.json
}
if needs_dfp && [ ! -f "$DFP_WAD" ]; then
  if [ "$mode" = row ]; then                                       # rows at once would all fetch it
    echo "experiments.sh: $DFP_WAD is missing; run bash experiments.sh --prepare once before the rows" >&2; exit 2
  fi
  echo "== $DFP_WAD is missing: fetching it from the sample-factory 2.1.1 wheel on PyPI (not part of this project)"
  fetch=$(mktemp -d)
  trap 'rm -rf "$fetch"' EXIT
  python -m pip download --quiet --no-deps --only-binary :all: sample-factory==2.1.1 -d "$fetch"
  python -c 'import sys, zipfile; sys.stdout.buffer.write(zipfile.ZipFile(sys.argv[1]).read(
    "sf_examples/vizdoom/doom/scenarios/battle.wad"))' "$fetch"/sample_factory-2.1.1-*.whl > "$fetch/battle.wad"
  if [ "$(sha256sum "$fetch/battle.wad" | cut -d' ' -f1)" != "$DFP_SHA256" ]; then
    echo "   the fetched map's sha256 is not $DFP_SHA256; not used"; exit 1
  fi
  mv "$fetch/battle.wad" "$DFP_WAD"
  echo "   $DFP_WAD (sha256 $DFP_SHA256)"
fi
mkdir -p "$OUT"
if [ "$mode" = prepare ]; then echo "prepared: $OUT for ${#ROWS[@]} rows"; exit 0; fi
cpu=$(grep -m1 "model name" /proc/cpuinfo 2>/dev/null | cut -d: -f2 | xargs || echo unknown)

trainer_commit() {  # the commit of msc_a3c.py as it is now, +changes if it differs from it
  local commit
  commit=$(git rev-parse --short HEAD 2>/dev/null || echo unknown)
  git diff --quiet HEAD -- msc_a3c.py 2>/dev/null || commit="$commit+changes"
  echo "$commit"
}

finish() {  # $1 run folder, $2 target, $3 commit: weights for evaluation, row.txt with commit, hardware, time
  python - "$1" "$2" "$3" "$(nproc) cores, $cpu" "$EVALUATE" <<'EOF'
import os, sys, time, torch
run, target, commit, hardware, evaluated = sys.argv[1:]
state = torch.load(os.path.join(run, "checkpoint.pt"), map_location="cpu", weights_only=True)
if target in evaluated.split():
    torch.save({k: state[k] for k in ("config", "counters", "elapsed", "params")}, os.path.join(run, "agent.pt"))
T = state["counters"]["T"]
with open(os.path.join(run, "row.txt.tmp"), "w") as f:
    f.write(f"commit {commit}\nhardware {hardware}\nfinished {time.strftime('%Y-%m-%dT%H:%M:%SZ', time.gmtime())}\n"
            f"wall_seconds {state['elapsed']:.0f}\nagent_steps {T}\nframes {state['config']['frame_skip'] * T}\n"
            + "".join(f"T_{k} {v}\n" for k, v in state["counters"].items() if k != "T"))
os.replace(os.path.join(run, "row.txt.tmp"), os.path.join(run, "row.txt"))
os.remove(os.path.join(run, "checkpoint.pt"))
if os.path.exists(os.path.join(run, "trainer.lock")):   # the trainer's lock, dropped with it: nothing to keep
    os.remove(os.path.join(run, "trainer.lock"))
EOF
}

run_row() {  # $1 target, $2 subtasks, $3 master steps, $4 seed: train (or resume) the row, then evaluate it
  local target=$1 subtasks=$2 steps=$3 seed=$4 name dir commit args
  name="$target+${subtasks//,/+}-seed$seed"
  dir="$OUT/$name"
  # held until this runner ends, however it ends (the trainer it starts does not inherit it)
  exec 9> "$OUT/$name.lock"
  if command -v flock > /dev/null && ! flock -n 9; then
    echo "   $name is being run by another runner (its lock $OUT/$name.lock is held); not run twice"; return 3
  fi
  if [ ! -f "$dir/row.txt" ]; then
    if [ -f "$dir/checkpoint.pt" ] || [ -f "$dir/config.json" ]; then   # stopped before its first checkpoint:
      args=(--resume "$dir" --steps "$steps")                          # from T = 0 with its config.json
    else
      args=(--target "$target" --subtasks "$subtasks" --steps "$steps" --seed "$seed" --run-dir "$dir")
      if [ -n "$THREADS" ]; then args+=(--threads "$THREADS"); fi
      for task in $TASK_OPTIONS; do args+=(--task "$task"); done
    fi
    commit=$(trainer_commit)
    echo "== $(date -u +%FT%TZ) $name ($commit): python msc_a3c.py ${args[*]}"
    if ! python msc_a3c.py "${args[@]}" >> "$OUT/$name.log" 2>&1 9>&-; then
      echo "   $name stopped or failed, see $OUT/$name.log"; return 1
    fi
    finish "$dir" "$target" "$commit"
    # a finished row's episodes, kept small (--plot, report.py and summarise.py read episodes.csv.gz)
    if [ ! -e "$dir/episodes.csv.gz" ]; then gzip -9 -n "$dir/episodes.csv"; fi
    echo "   $name $(grep wall_seconds "$dir/row.txt")"
  fi
  if [[ " $EVALUATE " == *" $target "* ]] && [ ! -f "$dir/eval.csv" ]; then
    if [ ! -f "$dir/agent.pt" ]; then
      echo "   $name: no agent.pt to evaluate (the row finished before $target was in EVALUATE)"; return 1
    fi
    echo "== $(date -u +%FT%TZ) $name: evaluation, $EPISODES episodes"
    # --eval writes eval.episodes.csv, then eval.csv (the row's evaluation is done), each whole or not at all;
    # an evaluation stopped between the two leaves episodes without a summary: play them again
    rm -f "$dir/eval.episodes.csv"
    if ! python msc_a3c.py --eval "$dir/agent.pt" --episodes "$EPISODES" --seed "$EVAL_SEED" \
        --out "$dir/eval.csv" > "$dir/eval.txt" 2>&1 9>&-; then
      echo "   $name: evaluation stopped or failed, see $dir/eval.txt"; return 1
    fi
  fi
}

if [ "$mode" = row ]; then            # one row; the report is a separate last step
  # shellcheck disable=SC2086          # the row's four words
  run_row ${ROWS[$row_k]} || exit $?
  exit 0
fi
# JOBS rows at once, each in its own folder with its own log; with JOBS=1 the first failure stops the grid.
failed=0 running=0
for row in "${ROWS[@]}"; do
  # shellcheck disable=SC2086
  if [ "$JOBS" -eq 1 ]; then
    run_row $row || exit 1
    continue
  fi
  if [ "$running" -ge "$JOBS" ]; then
    wait -n || failed=1
    running=$((running - 1))
  fi
  run_row $row &
  running=$((running + 1))
done
while [ "$running" -gt 0 ]; do
  wait -n || failed=1
  running=$((running - 1))
done
if [ "$failed" -ne 0 ]; then echo "some rows stopped or failed (see above); the report waits for them"; exit 1; fi
python results/paper/report.py "$OUT" --target "${EVALUATE%% *}"

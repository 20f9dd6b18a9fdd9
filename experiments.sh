#!/usr/bin/env bash
# The paper's experiment grid (sections 4.2-4.4) at one step budget and one seed set.
# Every row trains with the same --steps (the master's agent steps) and the same seeds;
# an interrupted row is resumed, a finished one is skipped. Logs go beside the runs.
#
#   STEPS=200000 SEEDS="1 2" bash experiments.sh          # the full grid
#   GRID="battle:none battle:c,cn,s" bash experiments.sh   # some rows
set -euo pipefail
cd "$(dirname "$0")"
STEPS=${STEPS:-200000}
SEEDS=${SEEDS:-"1 2"}
OUT=${OUT:-results/runs}
# target:subtasks. Table 1 / Figure 4: battle alone, with each subtask, with all three;
# Figure 5: each subtask alone; Figure 6: cn alone, with c, with s.
GRID=${GRID:-"battle:none battle:c,cn,s cn:none cn:c cn:s battle:c battle:cn battle:s c:none s:none"}
mkdir -p "$OUT"
for seed in $SEEDS; do
  for row in $GRID; do
    target=${row%%:*}
    subtasks=${row#*:}
    dir="$OUT/$target+${subtasks//,/+}-seed$seed"
    if [ -d "$dir" ]; then
      args=(--resume "$dir")
    else
      args=(--target "$target" --subtasks "$subtasks" --steps "$STEPS" --seed "$seed" --run-dir "$dir")
    fi
    echo "== $(date -u +%FT%TZ) $row seed $seed -> $dir"
    start=$(date +%s)
    python msc_a3c.py "${args[@]}" > "$dir.log" 2>&1 || { echo "   failed, see $dir.log"; continue; }
    echo "   $(( $(date +%s) - start )) s: $(tail -n 2 "$dir.log" | head -n 1)"
  done
done

#!/usr/bin/env bash
# One row of experiments.sh's grid per SLURM array task: row $SLURM_ARRAY_TASK_ID of
# `bash experiments.sh --list`, with the settings (OUT, GRID, SEEDS, THREADS, TASK_OPTIONS, EVALUATE,
# EPISODES, EVAL_SEED) of the shell that submits it: sbatch passes its environment on. From the project
# root, with the settings exported, after `bash experiments.sh --prepare` (makes OUT, where the array logs,
# and fetches DFP's map if a row needs it):
#
#   N=$(bash experiments.sh --list | wc -l)
#   sbatch --array=0-$((N - 1)) --cpus-per-task=${THREADS:-16} --output="$OUT/slurm-%a.log" results/paper/slurm.sbatch
#   python results/paper/report.py "$OUT"          # once the array is done: reads every finished row
#
# A task cut short (time limit, preemption) is stopped by SIGTERM with a checkpoint; submitted again, its
# row resumes; a finished row is skipped, and a row given to two tasks at once runs once (its lock).
# results/paper/slurm_selftest.sh runs a two-row array so on a single-node SLURM of this machine.
#SBATCH --job-name=msc-grid
#SBATCH --cpus-per-task=16
#SBATCH --time=08:00:00
#SBATCH --signal=TERM@120
#SBATCH --output=slurm-%A_%a.log
# --cpus-per-task: the trainer's threads (THREADS, default 16; pass the row's, as README's command does);
# --time: a 4 M joint row, the grid's longest (its wall time on 2 cores: results/table1/README.md), fits.
set -euo pipefail
cd "${SLURM_SUBMIT_DIR:-.}"
exec bash experiments.sh --row "${SLURM_ARRAY_TASK_ID:?submit with sbatch --array}"

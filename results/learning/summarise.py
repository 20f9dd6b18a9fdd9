"""Summarise training runs from their episodes.csv: per task, the mean over the episodes that ended in
each fifth of its steps T_i, and over its last 100 episodes, of reward (raw, as paid), length (agent
steps) and the task's measures.

    python results/learning/summarise.py results/learning/runs/*/
"""
import csv
import json
import os
import sys

import numpy as np

for run_dir in sys.argv[1:]:
    with open(os.path.join(run_dir, "episodes.csv"), newline="") as f:
        rows = list(csv.DictReader(f))
    config = json.load(open(os.path.join(run_dir, "config.json")))
    for task in config["tasks"]:
        mine = [r for r in rows if r["task"] == task]
        if not mine:
            continue
        print(f"{os.path.basename(os.path.normpath(run_dir))}: {task}, seed {config['seed']}, {len(mine)} episodes, "
              f"T_i {mine[-1]['T_i']}, {float(mine[-1]['wall_time']):.0f} s")
        for column in ("reward", "length", "kills", "items", "medkits"):
            values = np.array([float(r[column]) for r in mine if r.get(column) not in (None, "")])
            if len(values) < len(mine):
                continue
            fifth = np.minimum(5 * np.array([int(r["T_i"]) for r in mine]) // int(mine[-1]["T_i"]), 4)
            fifths = " ".join(f"{values[fifth == k].mean():9.4g}" if (fifth == k).any() else "        -"
                              for k in range(5))
            last = values[-100:]
            print(f"  {column:8s} fifths {fifths} | last 100: {last.mean():.4g} (se {last.std() / 10:.2g})")

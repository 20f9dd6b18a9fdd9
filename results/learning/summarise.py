"""Summarise training runs from their episodes.csv (or episodes.csv.gz): per task, the mean over the episodes that ended in
each fifth of its steps T_i, and over its last 100 episodes, of reward (raw, as paid), length (agent
steps) and the task's measures. Then, for each task trained alone, pass or fail against the learning
issue's targets (Battle: from the run's eval.csv, which experiments.sh writes).

    python results/learning/summarise.py results/learning/runs/*/
"""
import csv
import json
import os
import sys

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(os.path.dirname(HERE)))
import msc_a3c as msc  # noqa: E402 - episode_rows reads episodes.csv or episodes.csv.gz


def untrained(task):
    """The untrained policy's 200-episode evaluation of `task` (eval-<task>-untrained.csv) as a dict."""
    with open(os.path.join(HERE, f"eval-{task}-untrained.csv"), newline="") as f:
        return {k: float(v) for k, v in next(csv.DictReader(f)).items() if k.endswith(("_mean", "_std"))}


def check(run_dir, task, mine):
    """One line: the target of the learning issue for `task` alone, the run's numbers, PASS or FAIL."""
    last = mine[-100:]
    reward = np.mean([float(r["reward"]) for r in last])
    length = np.mean([float(r["length"]) for r in last])
    if task == "s":
        ok, text = reward >= 30 and length <= 40, f"last 100: reward {reward:+.1f} (>= +30), {length:.1f} steps (<= 40)"
    elif task == "c":
        ok, text = length >= 375, f"last 100: length {length:.0f} (>= 375)"
    elif task == "cn":
        base = untrained("cn")["length_mean"]
        ok, text = length >= 1.5 * base, f"last 100: length {length:.0f} (>= 1.5 x untrained {base:.0f} = {1.5 * base:.0f})"
    else:
        path = os.path.join(run_dir, "eval.csv")
        if not os.path.isfile(path):
            return f"{task}: no eval.csv (python msc_a3c.py --eval RUN/agent.pt --episodes 200 --seed 100 --out RUN/eval.csv)"
        with open(path, newline="") as f:
            row = next(csv.DictReader(f))
        base = untrained("battle")
        frag, items = float(row["kills_mean"]), float(row["items_mean"])
        ok = frag >= 2 * base["kills_mean"] and items >= 2 * base["items_mean"]
        text = (f"{row['episodes']} evaluation episodes: Frag {frag:.2f} (>= 2 x {base['kills_mean']:.2f}), "
                f"Items {items:.2f} (>= 2 x {base['items_mean']:.2f})")
    return f"{task} alone, last episode at T_i {mine[-1]['T_i']}: {text}: {'PASS' if ok else 'FAIL'}"


checks = []
for run_dir in sys.argv[1:]:
    rows = msc.episode_rows(run_dir)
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
        if not config["subtasks"]:
            checks.append(f"{os.path.basename(os.path.normpath(run_dir))}, seed {config['seed']}: "
                          + check(run_dir, task, mine))
if checks:
    print("\nTargets of the learning work (README, Learning), each task alone:")
    print("\n".join(checks))

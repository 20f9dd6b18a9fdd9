"""The paper's tables and figures from the runs of experiments.sh: Table 1 with the ratio joint / alone,
each task's measures by fifth of its steps (Figures 4-6, at equal T_i), and the figures (needs matplotlib).

    python results/paper/report.py results/paper/runs > results/paper/report.txt
"""
import csv
import glob
import json
import os
import re
import sys

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, ROOT)
import msc_a3c as msc  # noqa: E402 - the trainer's plot and task table

PAPER_TABLE1 = {"none": (52.2, 9.6), "c": (64.2, 27.1), "cn": (65.1, 21.2), "s": (79.4, 18.5),
                "c+cn+s": (82.9, 31.6)}      # the paper's Table 1: Frag, Items (5,000 episodes per agent)
UNTRAINED = os.path.join(ROOT, "results", "learning", "eval-battle-untrained.csv")


def read_runs(out):
    """Finished run folders of `out` (row.txt written) by kind ("battle+c+cn+s"), each [(seed, folder)]."""
    kinds, unfinished = {}, []
    for path in sorted(glob.glob(os.path.join(out, "*-seed*"))):
        match = re.fullmatch(r"(.+)-seed(\d+)", os.path.basename(path))
        if match and os.path.isdir(path):
            if os.path.isfile(os.path.join(path, "row.txt")):
                kinds.setdefault(match[1], []).append((int(match[2]), path))
            else:
                unfinished.append(os.path.basename(path))
    if unfinished:
        print(f"not finished, left out: {', '.join(unfinished)}\n")
    return {k: sorted(v) for k, v in kinds.items()}


def row_info(path):
    """row.txt of a finished row as a dict ('' values where the row has not finished)."""
    try:
        with open(os.path.join(path, "row.txt")) as f:
            return dict(line.rstrip("\n").split(" ", 1) for line in f if " " in line)
    except FileNotFoundError:
        return {}


def episodes(path, task):
    """(T_i, episode rows) of one task of a run, in the order they ended."""
    with open(os.path.join(path, "episodes.csv"), newline="") as f:
        rows = [r for r in csv.DictReader(f) if r["task"] == task]
    return np.array([int(r["T_i"]) for r in rows]), rows


def mean_se(values):
    """Mean and standard error over seeds (se 0 for one seed)."""
    values = np.asarray(values, dtype=float)
    return values.mean(), (values.std(ddof=1) / np.sqrt(len(values)) if len(values) > 1 else 0.0)


def evaluation(path):
    """An eval.csv's Frag and Items means, and the text 'mean +- standard error' of each over its episodes."""
    with open(path, newline="") as f:
        r = next(csv.DictReader(f))
    n = int(r["episodes"])
    cells = [f"{float(r[m + '_mean']):7.2f} +- {float(r[m + '_std']) / n ** .5:4.2f}" for m in ("kills", "items")]
    return n, float(r["kills_mean"]), float(r["items_mean"]), " ".join(cells)


def table1(kinds):
    """Table 1: each Battle agent's evaluation, the mean over seeds, and the ratio joint / alone."""
    print("## Table 1: Battle, Frag and Items per evaluation episode")
    print("mean +- standard error over the episodes of each agent; over seeds: mean, sd over seeds (n)\n")
    print(f"{'agent':24s} {'seed':>4s} {'episodes':>8s} {'Frag':>15s} {'Items':>15s} {'wall':>7s} {'frames':>10s}  commit")
    means, commits = {}, {}
    if os.path.isfile(UNTRAINED):
        n, _, _, cells = evaluation(UNTRAINED)
        print(f"{'untrained policy':24s} {'':>4s} {n:8d} {cells}")
    for subtasks in PAPER_TABLE1:
        name = f"battle+{subtasks}"
        per_seed = []
        for seed, path in kinds.get(name, []):
            if not os.path.isfile(os.path.join(path, "eval.csv")):
                continue
            n, frag, items, cells = evaluation(os.path.join(path, "eval.csv"))
            info = row_info(path)
            wall = f"{int(info['wall_seconds']) / 60:.0f} min" if "wall_seconds" in info else "-"
            print(f"{name:24s} {seed:4d} {n:8d} {cells} {wall:>7s} {info.get('frames', '-'):>10s}  "
                  f"{info.get('commit', '-').split()[0]}")
            per_seed.append((frag, items))
            commits.setdefault(subtasks, set()).add(info.get("commit", "-").split()[0])
        if per_seed:
            frags, items = np.array(per_seed).T
            sd = lambda v: f"{v.std(ddof=1):.2f}" if len(v) > 1 else "-"   # noqa: E731
            print(f"{name + ', over seeds':24s} {'':4s} {'':8s} {frags.mean():7.2f} sd {sd(frags):>5s}"
                  f" {items.mean():7.2f} sd {sd(items):>5s}   ({len(per_seed)} seeds)")
            means[subtasks] = (frags, items)
    print()
    if "none" in means and len(means) > 1:
        print("ratio to Battle alone: means over seeds, +- propagated from the standard errors over seeds")
        for subtasks, (frags, _) in means.items():
            if subtasks == "none":
                continue
            parts = []
            for k, label in ((0, "Frag"), (1, "Items")):
                (a, sa), (b, sb) = mean_se(means[subtasks][k]), mean_se(means["none"][k])
                error = f" +- {a / b * np.hypot(sa / a, sb / b):.2f}" if len(frags) > 1 else " (one seed: no error)"
                paper = PAPER_TABLE1[subtasks][k] / PAPER_TABLE1["none"][k]
                parts.append(f"{label} {a / b:.2f}{error} (paper {paper:.2f})")
            print(f"  battle+{subtasks}: " + ", ".join(parts) + f"; {len(frags)} seeds against {len(means['none'][0])};"
                  f" commits {','.join(sorted(commits[subtasks]))} against {','.join(sorted(commits['none']))}")
        print()


def by_fifths(title, groups, task, measures):
    """Each group's measures over the episodes that ended in each fifth of [0, T_end], mean over seeds,
    where T_end is the smallest last T_i of all the runs: a comparison at equal T_i."""
    runs = {}
    for label, members in groups:
        with_episodes = [(seed, *episodes(path, task)) for seed, path in members]
        if any(len(t_i) for _, t_i, _ in with_episodes):
            runs[label] = [run for run in with_episodes if len(run[1])]
    if not runs:
        return
    end = min(int(t_i[-1]) for members in runs.values() for _, t_i, _ in members)
    print(f"## {title}")
    print(f"{task}: mean per episode over the episodes that ended in each fifth of T_i in [0, {end}] (equal T_i "
          "for every run); then over seeds (the seeds' range in brackets)\n")
    print(f"{'run':30s} {'seeds':>6s} {'measure':8s} " + " ".join(f"{'fifth ' + str(k + 1):>24s}" for k in range(5)))
    for label, members in runs.items():
        for measure in measures:
            cells = []
            for k in range(5):
                low, high = k * end / 5, (k + 1) * end / 5
                values = []
                for _, t_i, rows in members:
                    inside = [float(r[measure]) for t, r in zip(t_i, rows) if low < t <= high]
                    if inside:
                        values.append(np.mean(inside))
                if values:
                    span = f" [{min(values):.4g},{max(values):.4g}]" if len(values) > 1 else ""
                    cells.append(f"{np.mean(values):.4g}{span}")
                else:
                    cells.append("-")
            print(f"{label:30s} {','.join(str(r[0]) for r in members):>6s} {measure:8s} "
                  + " ".join(f"{c:>24s}" for c in cells))
    print()


def first_last_fifth(kinds, name):
    """Issue 10's check of a joint run: each task's measure over its first and last fifth of episodes."""
    for seed, path in kinds.get(name, []):
        with open(os.path.join(path, "config.json")) as f:
            tasks = json.load(f)["tasks"]
        print(f"## {name}, seed {seed}: each task's first and last fifth of its episodes\n")
        for task in tasks:
            t_i, rows = episodes(path, task)
            if len(rows) < 5:
                continue
            fifth = len(rows) // 5
            cols = [msc.TASKS[task]["curve"]] + [m for m in ("kills", "items", "medkits") if m in msc.TASKS[task]["measures"]]
            text = ", ".join(f"{m} {np.mean([float(r[m]) for r in rows[:fifth]]):.4g} -> "
                             f"{np.mean([float(r[m]) for r in rows[-fifth:]]):.4g}" for m in cols)
            print(f"  {task:7s} {len(rows):5d} episodes, T_i {t_i[-1]}: {text}")
        print()


def figures(kinds, out_dir):
    """Figures 4, 5 and 6 as PNG files in out_dir (this script's own files: each is rewritten)."""
    try:
        import matplotlib  # noqa: F401 - optional
    except ImportError:
        print("figures: skipped (matplotlib is not installed)")
        return
    plans = [("fig4-battle.png", ["battle+none", "battle+c+cn+s"], ["battle"], None),
             ("fig4-battle-rows.png", ["battle+none", "battle+c", "battle+cn", "battle+s", "battle+c+cn+s"],
              ["battle"], 1),                       # seed 1 of every kind
             ("fig5-slaves.png", ["c+none", "cn+none", "s+none", "battle+c+cn+s"], ["c", "cn", "s"], None),
             ("fig6-cn.png", ["cn+none", "cn+c", "cn+s"], ["cn"], None)]
    for filename, names, tasks, only_seed in plans:
        chosen = [p for n in names for s, p in kinds.get(n, []) if only_seed in (None, s)]
        if not chosen:
            continue
        target = os.path.join(out_dir, filename)
        if os.path.exists(target):
            os.remove(target)
        try:
            msc.plot_runs(chosen, target, tasks=tasks)
        except SystemExit:                          # plot_runs said why (no episodes yet)
            print(f"{filename}: not drawn")


def main(out):
    kinds = read_runs(out)
    if not kinds:
        sys.exit(f"report.py: no runs in {out}")
    table1(kinds)
    first_last_fifth(kinds, "battle+c+cn+s")
    pick = lambda *names: [(n, kinds[n]) for n in names if n in kinds]   # noqa: E731
    by_fifths("Figure 4: Battle alone and with subtasks, at equal master steps", pick(
        "battle+none", "battle+c", "battle+cn", "battle+s", "battle+c+cn+s"), "battle", ["reward", "kills", "items"])
    for task in ("c", "cn", "s"):
        by_fifths(f"Figure 5: {task} alone and as a slave of Battle, at equal T_i", pick(f"{task}+none", "battle+c+cn+s"),
                  task, [msc.TASKS[task]["curve"]])
    by_fifths("Figure 6: cn alone, with c, with s, at equal T_i", pick("cn+none", "cn+c", "cn+s"), "cn", ["length"])
    out = os.path.abspath(out)   # results/paper/runs draws results/paper/fig*.png; another folder, its own
    figures(kinds, os.path.dirname(out) if os.path.basename(out) == "runs" else out)


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else os.path.join(ROOT, "results", "paper", "runs"))

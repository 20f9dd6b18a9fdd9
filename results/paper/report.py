"""The paper's tables and figures from the runs of experiments.sh: Table 1 with the ratio joint / alone
and its 95% interval over seeds, each task's measures by fifth of its steps (Figures 4-6, at equal T_i,
with intervals of the differences), and the figures (needs matplotlib).

    python results/paper/report.py results/paper/runs > results/paper/report.txt
    python results/paper/report.py OUT [--target NAME] [--control DIR]   # another grid, its 8-thread control

Seeds are the unit: each agent's evaluation mean (or a run's mean over a fifth of its episodes) is one
value, and two kinds are compared by their seeds' values. The interval of a ratio is Welch's on the log
of the seed means, exp(mean log a - mean log b +- t se); the p-value is Welch's two-sided test of the same
difference. (No bootstrap: with three seeds a kind it has 10 distinct resamples and its intervals fall far
short of 95%.) Numpy only: the t distribution is integrated here.
"""
import csv
import glob
import json
import math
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
    rows = [r for r in msc.episode_rows(path) if r["task"] == task]
    return np.array([int(r["T_i"]) for r in rows]), rows


def t_cdf(t, df):
    """Student's t distribution function, numpy only: its density integrated in theta = atan(x / sqrt(df)),
    where it is cos(theta)^(df - 1), bounded on [0, pi/2) for df >= 1 (accurate to about 1e-7)."""
    theta = np.linspace(0.0, math.atan(abs(t) / math.sqrt(df)), 20001)
    f = np.cos(theta) ** (df - 1)
    norm = math.exp(math.lgamma((df + 1) / 2) - math.lgamma(df / 2)) / math.sqrt(math.pi)
    half = norm * float(np.sum((f[1:] + f[:-1]) / 2 * np.diff(theta)))
    return min(max(0.5 + math.copysign(half, t), 0.0), 1.0)


def t_quantile(p, df):
    """The t value with t_cdf(t, df) = p, by bisection."""
    low, high = -1e3, 1e3
    for _ in range(100):
        mid = (low + high) / 2
        low, high = (mid, high) if t_cdf(mid, df) < p else (low, mid)
    return (low + high) / 2


def welch(a, b):
    """Welch's test of mean(a) - mean(b): (difference, its 95% interval, two-sided p), or None below 2 seeds."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    if len(a) < 2 or len(b) < 2:
        return None
    va, vb = a.var(ddof=1) / len(a), b.var(ddof=1) / len(b)
    diff, se = a.mean() - b.mean(), math.sqrt(va + vb)
    if se == 0:
        return diff, (diff, diff), 0.0 if diff else 1.0
    df = (va + vb) ** 2 / (va ** 2 / (len(a) - 1) + vb ** 2 / (len(b) - 1))
    half = t_quantile(0.975, df) * se
    return diff, (diff - half, diff + half), 2 * (1 - t_cdf(abs(diff) / se, df))


def ratio_interval(a, b):
    """Two kinds' seed values: the ratio of their means, the ratio of their geometric means with Welch's 95%
    interval on the logs and its p; the last three None below 2 seeds a kind or with a value <= 0."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    ratio = a.mean() / b.mean()
    if len(a) < 2 or len(b) < 2 or (a <= 0).any() or (b <= 0).any():
        return ratio, None, None, None
    diff, (low, high), p = welch(np.log(a), np.log(b))
    return ratio, math.exp(diff), (math.exp(low), math.exp(high)), p


def verdict(interval, paper, why="one seed"):
    """The words an interval allows, against 1 (no effect) and the paper's ratio."""
    if interval is None:
        return f"{why}: no interval, no verdict"
    low, high = interval
    if low > 1:
        words = "reproduced in direction (interval above 1)"
    elif high < 1:
        words = "the opposite of the paper's direction (interval below 1)"
    else:
        words = "not distinguished from 1"
    if high < paper:
        return words + f"; below the paper's size ({paper:.2f})"
    if low > paper:
        return words + f"; above the paper's size ({paper:.2f})"
    return words + f"; the paper's size ({paper:.2f}) inside the interval"


def evaluation(path):
    """An eval.csv's Frag and Items means (None where its task does not count one), and the text
    'mean +- standard error' of each over its episodes."""
    with open(path, newline="") as f:
        r = next(csv.DictReader(f))
    n = int(r["episodes"])
    means = [float(r[m + "_mean"]) if m + "_mean" in r else None for m in ("kills", "items")]
    cells = [f"{mean:7.2f} +- {float(r[m + '_std']) / n ** .5:4.2f}" if mean is not None else f"{'-':>15s}"
             for m, mean in zip(("kills", "items"), means)]
    return n, means[0], means[1], " ".join(cells)


def table1(kinds, target="battle", control=None):
    """Table 1: each agent's evaluation, the mean over seeds, and the ratios to the target alone (and to the
    control: the target alone on as many threads as the joint run gives it) with intervals and verdicts."""
    budgets = sorted({json.load(open(os.path.join(path, "config.json")))["thresholds"][target]
                      for source in (kinds, control or {}) for name, runs in source.items()
                      if name.startswith(target + "+") for _, path in runs})
    print(f"## Table 1: {target}, Frag and Items per evaluation episode; budget: "
          f"{' and '.join(f'{b:,}' for b in budgets)} master steps")
    print("mean +- standard error over the episodes of each agent; over seeds: mean, sd over seeds (n)\n")
    print(f"{'agent':24s} {'seed':>4s} {'episodes':>8s} {'Frag':>15s} {'Items':>15s} {'wall':>7s} {'frames':>10s}  commit")
    means, commits = {}, {}
    if os.path.isfile(UNTRAINED) and target == "battle":
        n, _, _, cells = evaluation(UNTRAINED)
        print(f"{'untrained policy':24s} {'':>4s} {n:8d} {cells}")
    groups = [(subtasks, f"{target}+{subtasks}", kinds) for subtasks in PAPER_TABLE1]
    if control:
        groups.append(("control", f"{target}+none", control))
    for subtasks, name, source in groups:
        per_seed = []
        for seed, path in source.get(name, []):
            if not os.path.isfile(os.path.join(path, "eval.csv")):
                continue
            n, frag, items, cells = evaluation(os.path.join(path, "eval.csv"))
            info = row_info(path)
            wall = f"{int(info['wall_seconds']) / 60:.0f} min" if "wall_seconds" in info else "-"
            label = name + (" (control)" if subtasks == "control" else "")
            print(f"{label:24s} {seed:4d} {n:8d} {cells} {wall:>7s} {info.get('frames', '-'):>10s}  "
                  f"{info.get('commit', '-').split()[0]}")
            per_seed.append((frag, items))
            commits.setdefault(subtasks, set()).add(info.get("commit", "-").split()[0])
        if per_seed:
            # a measure the target does not count (None) has no mean, no ratio and no verdict
            columns = [None if None in v else np.array(v, dtype=float) for v in zip(*per_seed)]
            sd = lambda v: f"{v.std(ddof=1):.2f}" if len(v) > 1 else "-"   # noqa: E731
            cells = [f"{v.mean():7.2f} sd {sd(v):>5s}" if v is not None else f"{'-':>15s}" for v in columns]
            label = name + (" (control)" if subtasks == "control" else "")
            seeds = f"{len(per_seed)} seed{'s' * (len(per_seed) != 1)}"
            print(f"{label + ', over seeds':24s} {'':4s} {'':8s} {' '.join(cells)}   ({seeds})")
            means[subtasks] = columns
    print()
    for base, title in (("none", f"{target} alone (16 threads)"), ("control", f"the control ({target} alone, 8 threads)")):
        if base not in means or len(means) < 2 or all(v is None for v in means[base]):   # c, cn: neither
            continue
        print(f"ratio to {title}: mean over seeds / mean over seeds; then the ratio of geometric means with its "
              "95% interval (Welch on the log of the seed means) and p (Welch, two-sided); the verdict follows "
              "that interval")
        for subtasks in PAPER_TABLE1:
            if subtasks == "none" or subtasks not in means:
                continue
            for k, label in ((0, "Frag"), (1, "Items")):
                a, b = means[subtasks][k], means[base][k]
                if a is None or b is None:
                    continue
                ratio, geometric, interval, p = ratio_interval(a, b)
                paper = PAPER_TABLE1[subtasks][k] / PAPER_TABLE1["none"][k]
                detail = (f"(geometric {geometric:.2f} [{interval[0]:.2f}, {interval[1]:.2f}] p = {p:.2f})"
                          if interval else "")
                why = "one seed" if min(len(a), len(b)) < 2 else "a seed value <= 0"
                print(f"  {target}+{subtasks} {label:5s} {ratio:.2f} {detail}: {verdict(interval, paper, why)}; "
                      f"{len(means[subtasks][k])} seeds against {len(means[base][k])}; commits "
                      f"{','.join(sorted(commits[subtasks]))} against {','.join(sorted(commits[base]))}")
        print()


def by_fifths(title, groups, task, measures):
    """Each group's measures over the episodes that ended in each fifth of [0, T_end], mean over seeds,
    where T_end is the smallest last T_i of all the runs: a comparison at equal T_i."""
    runs = {}
    for label, members in groups:
        with_episodes = [(seed, *episodes(path, task)) for seed, path in members]
        if any(len(t_i) for _, t_i, _ in with_episodes):
            runs[label] = [run for run in with_episodes if len(run[1])]
    measures = [m for m in measures if any(r.get(m) for members in runs.values() for _, _, rows in members
                                           for r in rows)]        # what the task counts (s: no items)
    if not runs or not measures:
        return {}
    end = min(int(t_i[-1]) for members in runs.values() for _, t_i, _ in members)
    print(f"## {title}")
    print(f"{task}: mean per episode over the episodes that ended in each fifth of T_i in [0, {end}] (equal T_i "
          "for every run); then over seeds (the seeds' range in brackets)\n")
    print(f"{'run':30s} {'seeds':>6s} {'measure':8s} " + " ".join(f"{'fifth ' + str(k + 1):>24s}" for k in range(5)))
    seed_values = {}                                 # (label, measure) -> each seed's mean in each fifth
    for label, members in runs.items():
        for measure in measures:
            cells, table = [], []
            for _, t_i, rows in members:
                table.append([np.mean(inside) if inside else np.nan for inside in
                              ([float(r[measure]) for t, r in zip(t_i, rows)
                                if r[measure] and k * end / 5 < t <= (k + 1) * end / 5]
                               for k in range(5))])
            seed_values[label, measure] = np.array(table)
            for k in range(5):
                values = [v for v in seed_values[label, measure][:, k] if not np.isnan(v)]
                if values:
                    span = f" [{min(values):.4g},{max(values):.4g}]" if len(values) > 1 else ""
                    cells.append(f"{np.mean(values):.4g}{span}")
                else:
                    cells.append("-")
            print(f"{label:30s} {','.join(str(r[0]) for r in members):>6s} {measure:8s} "
                  + " ".join(f"{c:>24s}" for c in cells))
    print("\nlast fifth / fourth fifth (the budget rule's figure; within 10% of 1: stopped improving), each seed, "
          "then of the seeds' means:")
    for label, members in runs.items():
        for measure in measures:
            table = seed_values[label, measure]
            ratios = [fifth_ratio(row[None]) for row in table] + [fifth_ratio(table)]   # each seed, then the means
            text = [f"{r:.{2 if k < len(table) else 3}f}" if r is not None else "-" for k, r in enumerate(ratios)]
            by_seed = ", ".join(f"seed {run[0]} {t}" for run, t in zip(members, text))
            print(f"  {label} {measure}: {by_seed}; means {text[-1]}")
    print()
    reference = next(iter(runs))
    for label in list(runs)[1:]:
        for measure in measures:
            a, b = seed_values[label, measure], seed_values[reference, measure]
            parts = []
            for what, pick in (("last fifth", lambda v: v[:, 4]), ("mean of the five fifths", lambda v: v.mean(1))):
                x, y = pick(a), pick(b)
                x, y = x[~np.isnan(x)], y[~np.isnan(y)]
                test = welch(x, y)
                if test is None:
                    parts.append(f"{what}: one seed, no interval")
                    continue
                diff, (low, high), p = test
                words = "higher" if low > 0 else "lower" if high < 0 else "not distinguished"
                parts.append(f"{what} {diff:+.4g} [{low:+.4g}, {high:+.4g}] p = {p:.2f}: {words}")
            print(f"  {label} - {reference}, {measure}: " + "; ".join(parts))
    if len(runs) > 1:
        print("  (difference of the seed means; 95% interval and two-sided p by Welch over seeds)\n")
    return seed_values


def fifth_ratio(by_fifth):
    """stopped_improving's ratio, or None where the fourth or the last fifth has no episodes or the fourth's
    mean is not above 0 (by_fifth: one row per seed)."""
    fifths = np.asarray(by_fifth, float)[:, 3:5]
    if np.isnan(fifths).all(axis=0).any():
        return None
    fourth, last = np.nanmean(fifths, axis=0)
    return last / fourth if fourth > 0 else None


def stopped_improving(by_fifth):
    """The budget rule of results/table1: the seeds' mean of the last fifth over that of the fourth, and
    whether it lies within 10% of 1 (by_fifth: one row per seed, five fifths)."""
    fourth, last = np.nanmean(np.asarray(by_fifth, float)[:, 3:5], axis=0)
    return last / fourth, abs(last / fourth - 1) <= 0.1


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
            spec = msc.TASKS.get(task, dict(curve="reward", measures=("health", "kills", "items")))   # a --task
            cols = [spec["curve"]] + [m for m in ("kills", "items", "medkits") if m in spec["measures"]]
            text = ", ".join(f"{m} {np.mean([float(r[m]) for r in rows[:fifth]]):.4g} -> "
                             f"{np.mean([float(r[m]) for r in rows[-fifth:]]):.4g}" for m in cols)
            print(f"  {task:7s} {len(rows):5d} episodes, T_i {t_i[-1]}: {text}")
        print()


def figures(kinds, out_dir, target="battle"):
    """Figures 4, 5 and 6 as PNG files in out_dir (this script's own files: each is rewritten)."""
    try:
        import matplotlib  # noqa: F401 - optional
    except ImportError:
        print("figures: skipped (matplotlib is not installed)")
        return
    t = target
    slaves = [s for s in ("c", "cn", "s") if s != t]
    plans = [(f"fig4-{t}.png", [f"{t}+none", f"{t}+c+cn+s"], [t], None),
             (f"fig4-{t}-rows.png", [f"{t}+none", f"{t}+c", f"{t}+cn", f"{t}+s", f"{t}+c+cn+s"],
              [t], 1),                              # seed 1 of every kind
             ("fig5-slaves.png", [f"{s}+none" for s in slaves] + [f"{t}+c+cn+s"], slaves, None),
             ("fig6-cn.png", ["cn+none", "cn+c", "cn+s"], ["cn"], None)]
    for filename, names, tasks, only_seed in plans:
        chosen = [p for n in names for s, p in kinds.get(n, []) if only_seed in (None, s)]
        kinds_drawn = {n for n in names for s, _ in kinds.get(n, []) if only_seed in (None, s)}
        if not chosen or only_seed and len(kinds_drawn) < 2:        # the rows figure: seed 1 of several kinds
            continue
        target = os.path.join(out_dir, filename)
        if os.path.exists(target):
            os.remove(target)
        try:
            msc.plot_runs(chosen, target, tasks=tasks)
        except SystemExit:                          # plot_runs said why (no episodes yet)
            print(f"{filename}: not drawn")


def main(out, target="battle", control=None):
    kinds = read_runs(out)
    if not kinds:
        sys.exit(f"report.py: no runs in {out}")
    control_kinds = read_runs(control) if control else None
    table1(kinds, target, control_kinds)
    first_last_fifth(kinds, f"{target}+c+cn+s")
    pick = lambda *names: [(n, kinds[n]) for n in names if n in kinds]   # noqa: E731
    groups = pick(*(f"{target}+{s}" for s in ("none", "c", "cn", "s", "c+cn+s")))
    if control_kinds and f"{target}+none" in control_kinds:
        groups.append((f"{target}+none (control)", control_kinds[f"{target}+none"]))
    fig4 = by_fifths(f"Figure 4: {target} alone and with subtasks, at equal master steps", groups, target,
                     ["reward", "kills", "items"])
    if (f"{target}+none", "kills") in fig4:
        ratio, flat = stopped_improving(fig4[f"{target}+none", "kills"])
        words = ("within 10%: stopped improving by the rule" if flat else
                 "more than 10% above: still improving" if ratio > 1 else "more than 10% below: falling")
        print(f"Budget rule: {target} alone's Frag (kills), mean of its seeds, last fifth / fourth fifth = "
              f"{ratio:.3f}, {words}\n")
    for task in ("c", "cn", "s"):
        if task == target:                          # a slave is another task than the target
            continue
        by_fifths(f"Figure 5: {task} alone and as a slave of {target}, at equal T_i",
                  pick(f"{task}+none", f"{target}+c+cn+s"), task, [msc.TASKS[task]["curve"]])
    by_fifths("Figure 6: cn alone, with c, with s, at equal T_i", pick("cn+none", "cn+c", "cn+s"), "cn", ["length"])
    out = os.path.abspath(out)   # results/paper/runs draws results/paper/fig*.png; another folder, its own
    figures(kinds, os.path.dirname(out) if os.path.basename(out) == "runs" else out, target)


if __name__ == "__main__":
    import argparse
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("out", nargs="?", default=os.path.join(ROOT, "results", "paper", "runs"))
    parser.add_argument("--target", default="battle", help="the grid's target task (default battle)")
    parser.add_argument("--control", help="the folder of the target's 8-thread control rows")
    args = parser.parse_args()
    main(args.out, args.target, args.control)

"""Battle's Frag and Items per training episode against its T_i, a line per run folder, with Table 1's 4 M
budget marked: the main job beside Battle alone. Its moving average spans more episodes than --plot's
(SMOOTH), since 10 M steps hold some 12,000 Battle episodes. Needs matplotlib.

    python results/main-job/frag_figure.py OUT.png RUN [RUN ...]
"""
import os
import sys

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, ROOT)
import msc_a3c as msc  # noqa: E402 - the trainer's episode reader and moving average

SMOOTH = 200                 # episodes per moving average
TABLE1_BUDGET = 4_000_000    # master steps of Table 1's rows


def main(out, run_dirs):
    os.environ["MPLBACKEND"] = "Agg"
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(1, 2, figsize=(12, 4))
    for run_dir in run_dirs:
        config = msc.run_config(run_dir)
        name = "+".join([config["target"], *config["subtasks"]]) if config["subtasks"] else "battle alone"
        rows = [r for r in msc.episode_rows(run_dir) if r["task"] == "battle"]
        for ax, measure in zip(axes, ("kills", "items")):
            episodes = np.array(sorted((int(r["T_i"]), float(r[measure])) for r in rows))
            grid, mean, _, _ = msc.seed_band([episodes], SMOOTH, msc.PLOT_POINTS)
            ax.plot(grid, mean, label=f"{name}, seed {config['seed']} ({len(episodes):,} episodes)")
    for ax, title in zip(axes, ("Frag (monsters killed)", "Items (medkits and clips picked)")):
        ax.axvline(TABLE1_BUDGET, color="grey", linestyle="--", linewidth=1)
        ax.text(TABLE1_BUDGET, ax.get_ylim()[1], " Table 1's budget", va="top", fontsize=7, color="grey")
        ax.set_title(f"Battle: {title} per training episode")
        ax.set_xlabel("agent steps of Battle (T_i)")
        ax.set_ylabel(f"mean of {SMOOTH} episodes")
        ax.ticklabel_format(axis="x", style="sci", scilimits=(0, 0))
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out, dpi=100)
    print(f"figure: {out}")


if __name__ == "__main__":
    if len(sys.argv) < 3:
        sys.exit(__doc__.strip().splitlines()[-1].strip())
    main(sys.argv[1], [d.rstrip("/") for d in sys.argv[2:]])

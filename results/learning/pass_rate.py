"""The Shoot learning check on many seeds: per run, the last 100 episodes' mean reward, length and kill
rate, and the T_i from which every 20 episodes in a row pass the criterion (the first 20 to end are the
quickest, not yet a policy's: a first pass would come too early); then how many runs pass.

Criterion (README, results/learning.md): the last 100 episodes' mean reward at least +30 and mean
length at most 40 agent steps.

    python results/learning/pass_rate.py results/learning/fresh/s+none-seed*/
"""
import os
import sys

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(os.path.dirname(HERE)))
import msc_a3c as msc  # noqa: E402 - episode_rows reads episodes.csv or episodes.csv.gz

REWARD, LENGTH, LAST, WINDOW = 30.0, 40.0, 100, 20


def passes(rewards, lengths):
    """The criterion on a stretch of episodes."""
    return np.mean(rewards) >= REWARD and np.mean(lengths) <= LENGTH


def summary(run_dir):
    """(seed, last 100 reward, length, kill rate, T_i from which every 20 in a row pass or None, whether it passes)."""
    rows = [r for r in msc.episode_rows(run_dir) if r["task"] == "s"]
    rewards = np.array([float(r["reward"]) for r in rows])
    lengths = np.array([float(r["length"]) for r in rows])
    kills = np.array([float(r["kills"]) > 0 for r in rows])
    ok = [passes(rewards[k:k + WINDOW], lengths[k:k + WINDOW]) for k in range(len(rows) - WINDOW + 1)]
    failed = [k for k, good in enumerate(ok) if not good]
    last_failed = failed[-1] if failed else -1
    first = int(rows[last_failed + WINDOW]["T_i"]) if last_failed + 1 < len(ok) else None
    seed = msc.run_config(run_dir)["seed"]
    return (seed, rewards[-LAST:].mean(), lengths[-LAST:].mean(), kills[-LAST:].mean(), first,
            passes(rewards[-LAST:], lengths[-LAST:]))


def main(run_dirs):
    results = sorted(summary(d) for d in run_dirs)
    print(f"| seed | last {LAST}: reward | length | kill rate | every {WINDOW} in a row pass from T_i | passes |")
    print("| --- | --- | --- | --- | --- | --- |")
    for seed, reward, length, kill, first, ok in results:
        print(f"| {seed} | {reward:+.1f} | {length:.1f} | {kill:.2f} | {first if first is not None else 'never':} | "
              f"{'yes' if ok else 'no'} |")
    print(f"\n{sum(r[-1] for r in results)} of {len(results)} runs pass (reward >= +{REWARD:g} and length <= "
          f"{LENGTH:g} over the last {LAST} episodes)")


if __name__ == "__main__":
    main(sys.argv[1:])

"""One Shoot engine's resident memory over many episodes: new_episode and a few agent steps each, as DoomTask plays.

    python results/engine-memory/engine_memory.py EPISODES STEPS [ENGINE_EPISODES]   # from the project root

ENGINE_EPISODES: episodes an engine plays before a new one takes its place (msc_a3c.py's default without it;
a number above EPISODES keeps one engine throughout, as before the bound)."""
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", ".."))
import msc_a3c as msc  # noqa: E402

episodes, steps = int(sys.argv[1]), int(sys.argv[2])
if len(sys.argv) > 3:
    msc.ENGINE_EPISODES = int(sys.argv[3])


def rss(pid):
    with open(f"/proc/{pid}/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2 ** 20


game, rng, started = msc.DoomTask("s", 1), np.random.default_rng(0), time.time()
print(f"episode 0 engine_rss_mb {rss(game.engine[0]):.1f} trainer_rss_mb {rss(os.getpid()):.1f}", flush=True)
for episode in range(1, episodes + 1):
    game.reset()
    for _ in range(steps):
        if game.step(int(rng.integers(msc.TASKS["s"]["n_actions"])))[1]:
            break
    if episode % 1000 == 0:
        print(f"episode {episode} engine_rss_mb {rss(game.engine[0]):.1f} trainer_rss_mb {rss(os.getpid()):.1f} "
              f"seconds {time.time() - started:.0f}", flush=True)
game.close()

"""The record of a long run from its log (the trainer's output, one part per start or --resume) and the
monitor's file: wall time, agent steps/s by tenth of T, resident memory, restarts, non-finite updates,
checkpoints and every line that is not a status line.

    python results/main-job/summarise.py results/main-job/battle+c+cn+s-seed1
"""
import gzip
import os
import re
import sys

import numpy as np

STATUS = re.compile(r"^\[\s*(\d+)s\] T=(\d+) .* (\d+) steps/s .* rss=(\d+)MB")


def read(path):
    """A text file's lines, gzipped or not."""
    opener = gzip.open if path.endswith(".gz") else open
    with opener(path, "rt") as f:
        return f.read().splitlines()


def parts(lines):
    """The log cut into its starts: each a list of (elapsed s, T, steps/s, rss MB, line); and the other lines."""
    runs, other = [], []
    for line in lines:
        match = STATUS.match(line)
        if not match:
            other.append(line)
            continue
        elapsed, T, rate, rss = (int(g) for g in match.groups())
        if not runs or elapsed < runs[-1][-1][0] or "(mean)" in runs[-1][-1][4]:
            runs.append([])                             # the clock starts again at each start
        runs[-1].append((elapsed, T, rate, rss, line))
    return runs, other


def faults(line):
    """restarts= and nonfinite= of a status line, summed over its tasks."""
    return {name: sum(int(n) for n in re.findall(rf" {name}=(\d+)", line)) for name in ("restarts", "nonfinite")}


def main(run_dir):
    log = next(p for p in (run_dir + ".log", run_dir + ".log.gz") if os.path.isfile(p))
    lines = read(log)
    runs, other = parts(lines)
    resumed = [int(m[1]) for m in (re.search(r"resumed at T=(\d+)", line) for line in lines if line.startswith("run folder"))
               if m] + [None]                         # a part's successor starts from its last checkpoint
    total, kept = 0, []
    print(f"{log}: {len(runs)} part(s)")
    for k, run in enumerate(runs):
        ticks = [r for r in run if "(mean)" not in r[4]]
        end = run[-1]
        total += end[0]
        rate = (f"{end[2]}" if "(mean)" in end[4] else       # no closing line: the rate between its first and last
                f"{(end[1] - ticks[0][1]) / max(end[0] - ticks[0][0], 1):.0f} (its status lines)")
        print(f"  part {k + 1}: {end[0] / 3600:.2f} h, T {ticks[0][1]:,} (first line) to {end[1]:,}, "
              f"mean {rate} agent steps/s, rss {ticks[0][3]} to {end[3]} MB, {faults(end[4])}")
        cut = resumed[k]
        if cut is not None and end[1] > cut:          # stopped uncleanly: the steps past its checkpoint were lost
            last = max((t[0] for t in ticks if t[1] <= cut), default=0)
            print(f"    lost: T {cut:,} to {end[1]:,} ({end[1] - cut:,} agent steps, about {end[0] - last} s), "
                  f"past the checkpoint part {k + 2} resumed from")
        kept += [t for t in ticks if cut is None or t[1] <= cut]
    print(f"wall time {total / 3600:.2f} h (lost steps included)")
    ticks = kept
    final = ticks[-1][1]
    print("agent steps/s by tenth of the final T (mean of the 10 s lines), and rss (MB) at its end:")
    for k in range(10):
        inside = [t for t in ticks if k * final / 10 < t[1] <= (k + 1) * final / 10]
        if inside:
            print(f"  {10 * k:3d}-{10 * k + 10:3d}%: {np.mean([t[2] for t in inside]):5.0f} steps/s, "
                  f"rss {inside[-1][3]} MB")
    monitor = os.path.join(os.path.dirname(run_dir), "monitor-" + os.path.basename(run_dir) + ".txt")
    if os.path.isfile(monitor):
        starts, rows = [], []                         # the monitor's minutes, cut where a trainer starts
        for line in read(monitor):
            if "trainer_rss" not in line:
                continue
            row = dict(f.split("=", 1) for f in line.split()[1:])
            if row["engines"] == "0":
                starts.append(len(rows))
            else:
                rows.append(row)
        cuts = sorted(set([0] + starts + [len(rows)]))
        stamps = {r["checkpoint_mtime"] for r in rows} - {"-"}
        print(f"monitor ({len(rows)} minutes with engines running, {len(stamps)} checkpoints seen), by part:")
        for a, b in zip(cuts, cuts[1:]):
            part = rows[a:b]
            print(f"  trainer rss {part[0]['trainer_rss']} to {part[-1]['trainer_rss']} MB (max "
                  f"{max(int(r['trainer_rss']) for r in part)}), engines' rss {part[0]['engines_rss']} to "
                  f"{part[-1]['engines_rss']} MB, {len(part)} minutes, engines {sorted({r['engines'] for r in part})}")
    print(f"{len(other)} other line(s):")
    for line in other:
        print("  " + line)


if __name__ == "__main__":
    main(sys.argv[1].rstrip("/"))

#!/usr/bin/env python3
"""Per Table I cell: the best classical planner of the cell minus a policy,
in AMD, paired over the seeds both ran (mean +- 95% t-interval; positive:
the policy needs fewer moves), from the episodes.jsonl of one or more
`learner eval --out DIR` runs on the same split.

    python3 scripts/vs_best_planner.py results/goals-dev [more dirs] \
        [--policy NAME ...] [--best maze1=nearest-goal,office1=tour,...] \
        [--against NAME] [--means]

--best names the planner of each cell (default: the dev split's best,
docs/planners.md: `nearest-goal` in mazes with one agent, `tour` in offices
with one, `assignment` with 2-4). --against NAME: one reference for every
cell instead (any policy, e.g. an earlier checkpoint: the rows are then
NAME minus each policy). --policy: the policies to print (default: every
policy that is not a reference). --means: two more columns, the mean of
the row's printed cells and of its multi-agent cells. One markdown row per policy;
**bold** where the interval excludes 0.
"""
import json
import math
import os
import re
import sys

DEV_BEST = {("maze", 1): "nearest-goal", ("office", 1): "tour"}
CELLS = [(k, a) for a in (1, 2, 3, 4) for k in ("maze", "office")]


def t95(df):
    # Student's t 0.975 quantile (Cornish-Fisher expansion around the normal;
    # within 1e-3 of the table for df >= 5).
    z = 1.959964
    return z + (z**3 + z) / (4 * df) + (5 * z**5 + 16 * z**3 + 3 * z) / (96 * df**2)


def paired(a, b):
    d = [x - y for x, y in zip(a, b)]
    n = len(d)
    m = sum(d) / n
    if n < 2:
        return m, float("nan")
    sd = math.sqrt(sum((x - m) ** 2 for x in d) / (n - 1))
    return m, t95(n - 1) * sd / math.sqrt(n)


def main(argv):
    dirs, wanted, best, means = [], [], {}, False
    it = iter(argv)
    for a in it:
        if a == "--policy":
            wanted.append(next(it))
        elif a == "--against":
            name = next(it)
            best = {c: name for c in CELLS}
        elif a == "--means":
            means = True
        elif a == "--best":
            for kv in next(it).split(","):
                cell, planner = kv.split("=")
                kind, agents = re.fullmatch(r"([a-z]+)(\d+)", cell).groups()
                best[(kind, int(agents))] = planner
        else:
            dirs.append(a)
    if not dirs:
        sys.exit(__doc__)
    amd = {}  # policy -> (map, agents) -> seed -> amd
    for d in dirs:
        # The main policy's episodes, and each --compare policy's in its
        # folder; a policy is named by its folder (the run's or planner's).
        for root, _, files in sorted(os.walk(d)):
            if "episodes.jsonl" not in files:
                continue
            with open(os.path.join(root, "episodes.jsonl")) as f:
                for line in f:
                    e = json.loads(line)
                    name = e["policy"] if root == d else os.path.basename(root)
                    if root == d and "/" in name:
                        name = name.split("/checkpoints/")[0].rstrip("/").split("/")[-1]
                    cell = (e["map_kind"], e["agents"])
                    amd.setdefault(name, {}).setdefault(cell, {})[e["seed"]] = e["amd"]
    if not amd:
        sys.exit(f"no episodes.jsonl under {dirs}")
    planner_of = lambda c: best.get(c) or DEV_BEST.get(c) or "assignment"
    # The cells some policy played (an evaluation of one team size needs
    # only that cell's planner).
    played = [c for c in CELLS if any(c in v for v in amd.values())]
    planners = {planner_of(c) for c in played}
    missing = planners - amd.keys()
    if missing:
        sys.exit(f"no episodes of {sorted(missing)} in {dirs}")
    unknown = [p for p in wanted if p not in amd]
    if unknown:
        sys.exit(f"--policy {unknown}: no episodes by that name in {dirs}; the names there: {sorted(amd)}")
    policies = wanted or [p for p in amd if p not in planners]
    cells = [c for c in played if c in amd[planner_of(c)]]
    extra = ["mean", "mean of the team cells"] if means else []
    print("| policy | " + " | ".join([f"{k} {a}" for k, a in cells] + extra) + " |")
    print("|:---|" + "---:|" * (len(cells) + len(extra)))
    print("| best planner of the cell | " + " | ".join([f"`{planner_of(c)}`" for c in cells] + [""] * len(extra)) + " |")
    for p in policies:
        row, diffs = [], {}
        for c in cells:
            mine, ref = amd[p].get(c, {}), amd[planner_of(c)][c]
            seeds = sorted(set(mine) & set(ref))
            if not seeds:
                row.append("")
                continue
            m, ci = paired([ref[s] for s in seeds], [mine[s] for s in seeds])
            diffs[c] = round(m, 1)  # the printed value
            text = f"{m:+.1f} ± {ci:.1f}"
            row.append(f"**{text}**" if abs(m) > ci else text)
        if means:
            # Means of the row's printed cells (each cell weighs the same, and
            # a reader can check them from the row).
            for sel in (list(diffs), [c for c in diffs if c[1] > 1]):
                row.append(f"{sum(diffs[c] for c in sel) / len(sel):+.2f}" if sel else "")
        print(f"| {p} | " + " | ".join(row) + " |")


if __name__ == "__main__":
    main(sys.argv[1:])

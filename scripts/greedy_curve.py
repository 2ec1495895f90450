#!/usr/bin/env python3
"""A greedy evaluation of a run's checkpoints: one CSV row per checkpoint.

  python3 scripts/greedy_curve.py runs/goals-ftc-s1 results/NAME/greedy_curve.csv \\
      [--every 4] [--maps maze,office] [--agents 1] [--episodes 100] [--split dev] [--learner PATH]

The training curves (metrics.csv) are the sampled policy's episodes; a
recipe is chosen on the greedy policy's dev-split AMD, which they do not
show. This runs `learner eval --action greedy` on every `--every`-th
checkpoint of the run (and always its newest), and writes per checkpoint
its trained samples (from its state.json) and the mean AMD and success rate
of every evaluated (map kind, team size) cell, e.g. `maze_1_amd`,
`office_1_success`. The grid is the run's own (its config's `env.height`
and `env.width`) unless `--height` / `--width` say otherwise. Every evaluation's own directory (episodes.jsonl,
summary.md) is kept under `--work` for paired comparisons. Standard
library only.
"""
import argparse
import csv
import json
import subprocess
import sys
from pathlib import Path


def cells(episodes: Path) -> dict:
    """Mean AMD and success rate per (map kind, team size) of an episodes.jsonl."""
    acc: dict = {}
    with open(episodes) as f:
        for line in f:
            r = json.loads(line)
            key = f"{r['map_kind']}_{r['agents']}"
            a = acc.setdefault(key, [0.0, 0, 0])
            a[0] += r["amd"]
            a[1] += 1
            a[2] += 1 if r["success"] else 0
    out = {}
    for key in sorted(acc):
        total, n, ok = acc[key]
        out[f"{key}_amd"] = f"{total / n:.2f}"
        out[f"{key}_success"] = f"{ok / n:.3f}"
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("run_dir", type=Path)
    p.add_argument("out", type=Path)
    p.add_argument("--every", type=int, default=1)
    p.add_argument("--maps", default="maze,office")
    p.add_argument("--agents", default="1,2,3,4")
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--split", default="dev")
    p.add_argument("--height", type=int)
    p.add_argument("--width", type=int)
    p.add_argument("--learner", default="learner")
    p.add_argument("--work", type=Path, default=Path("/tmp/greedy_curve"))
    a = p.parse_args()
    if a.every < 1:
        sys.exit("--every must be at least 1")
    ckpts = sorted(d for d in (a.run_dir / "checkpoints").glob("ckpt-*") if (d / "state.json").is_file())
    if not ckpts:
        sys.exit(f"{a.run_dir}/checkpoints holds no complete checkpoint")
    chosen = [c for i, c in enumerate(ckpts, 1) if i % a.every == 0]
    if chosen[-1:] != ckpts[-1:]:
        chosen.append(ckpts[-1])
    rows = []
    for c in chosen:
        state = json.loads((c / "state.json").read_text())
        out = a.work / f"{a.run_dir.name}-{c.name}"
        env = state["config"]["env"]
        h, w = a.height or env["height"], a.width or env["width"]
        cmd = [a.learner, "eval", "--split", a.split, "--episodes", str(a.episodes), "--maps", a.maps,
               "--agents", a.agents, "--height", str(h), "--width", str(w), "--policy", str(c),
               "--action", "greedy", "--out", str(out)]
        done = subprocess.run(cmd, capture_output=True, text=True)
        if done.returncode != 0:
            sys.exit(f"{' '.join(cmd)} failed:\n{done.stderr[-2000:]}")
        row = {"checkpoint": c.name, "samples": state["counters"]["samples_trained"]}
        row.update(cells(out / "episodes.jsonl"))
        rows.append(row)
        print(", ".join(f"{k} {v}" for k, v in row.items()), flush=True)
    a.out.parent.mkdir(parents=True, exist_ok=True)
    with open(a.out, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)


if __name__ == "__main__":
    main()

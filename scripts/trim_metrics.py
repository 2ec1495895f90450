#!/usr/bin/env python3
"""Copies the columns of a run's metrics.csv that the README's curves read.

  python3 scripts/trim_metrics.py runs/table1-no-icm/metrics.csv results/table1-no-icm/metrics.csv

Every column that `learner plot --run-dir DIR` (with or without `--compare`)
and `scripts/metrics_summary.py` read is kept, with a few more, so a directory
holding the trimmed file can stand in for the run directory (runs/ is not
committed): the figures of the README are redrawn from
`results/*/metrics.csv` on a fresh clone. Values keep 6
significant digits; a column the source lacks is left out. Standard library
only.
"""
import argparse
import csv
import re
import sys

KEEP = [
    "samples",
    "updates",
    "wall_s",
    "losses/entropy",
    "losses/kl",
    "losses/progress",
    "charts/stage",
    "charts/episodes",
    "charts/amd",
    "charts/success_rate",
    "charts/episode_length",
    "charts/samples_per_s",
    "charts/learning_rate",
    "charts/extrinsic_reward",
]
# Per team size, whatever sizes the run had.
TEAM = re.compile(r"charts/(amd|success)_agents_\d+$")


def short(v: str) -> str:
    """`v` with at most 6 significant digits (blanks and integers unchanged)."""
    try:
        return v if v == "" or v.lstrip("-").isdigit() else f"{float(v):.6g}"
    except ValueError:
        return v


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("src")
    p.add_argument("dst")
    a = p.parse_args()
    with open(a.src, newline="") as f:
        reader = csv.reader(f)
        header = next(reader, None)
        if header is None:
            sys.exit(f"{a.src}: empty file, no header")
        idx = [header.index(c) for c in KEEP if c in header]
        idx += [i for i, c in enumerate(header) if TEAM.match(c)]
        rows = [[short(r[i]) if i < len(r) else "" for i in idx] for r in reader if r]
    with open(a.dst, "w", newline="") as f:
        w = csv.writer(f, lineterminator="\n")
        w.writerow([header[i] for i in idx])
        w.writerows(rows)
    print(f"{a.dst}: {len(rows)} rows, {len(idx)} columns")


if __name__ == "__main__":
    main()

#!/usr/bin/env python3
"""Copies the columns of a run's metrics.csv that the README's curves read.

  python3 scripts/trim_metrics.py runs/table1-no-icm/metrics.csv results/table1-no-icm/metrics.csv

`learner plot --run-dir DIR --compare DIR2,...` and `scripts/metrics_summary.py`
read only these columns, so a directory holding the trimmed file can stand in
for the run directory (runs/ is not committed): the figures of the README are
redrawn from `results/*/metrics.csv` on a fresh clone. Values keep 6
significant digits; a column the source lacks is left out. Standard library
only.
"""
import argparse
import csv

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
] + [f"charts/{m}_agents_{k}" for k in range(1, 9) for m in ("amd", "success")]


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
        header = next(reader)
        idx = [header.index(c) for c in KEEP if c in header]
        rows = [[short(r[i]) if i < len(r) else "" for i in idx] for r in reader if r]
    with open(a.dst, "w", newline="") as f:
        w = csv.writer(f, lineterminator="\n")
        w.writerow([header[i] for i in idx])
        w.writerows(rows)
    print(f"{a.dst}: {len(rows)} rows, {len(idx)} columns")


if __name__ == "__main__":
    main()

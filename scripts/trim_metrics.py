#!/usr/bin/env python3
"""Copies a run's metrics.csv with fewer digits and without the service counters.

  python3 scripts/trim_metrics.py runs/table1-no-icm/metrics.csv results/table1-no-icm/metrics.csv

The columns come from the file's own header (the learner writes it from
the one list of metric names, learner/src/metrics.rs): every column is kept
except the `service/` namespace (connection counters, not training curves)
and columns with no value in any row, so a directory holding the trimmed
file can stand in for the run directory (runs/ is not committed) for
`learner plot --run-dir DIR` (with or without `--compare`) and
`scripts/metrics_summary.py`: the figures of the README are redrawn from
`results/*/metrics.csv` on a fresh clone. Values keep 6 significant digits.
Standard library only.
"""
import argparse
import csv
import sys

# Not training curves: the service's connection counters.
DROPPED_NAMESPACE = "service/"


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
        rows = [r for r in reader if r]
        idx = [
            i
            for i, c in enumerate(header)
            if not c.startswith(DROPPED_NAMESPACE)
            and any(i < len(r) and r[i] != "" for r in rows)
        ]
        rows = [[short(r[i]) if i < len(r) else "" for i in idx] for r in rows]
    with open(a.dst, "w", newline="") as f:
        w = csv.writer(f, lineterminator="\n")
        w.writerow([header[i] for i in idx])
        w.writerows(rows)
    print(f"{a.dst}: {len(rows)} rows, {len(idx)} columns")


if __name__ == "__main__":
    main()

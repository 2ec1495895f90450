#!/usr/bin/env python3
"""Reads a run directory's TensorBoard event files with TensorBoard's own
reader and checks that the training scalars are there, finite and in order.

The scalars to expect are not listed here: they are the columns of the
run's own metrics.csv (whose header the learner writes from the one list in
learner/src/metrics.rs) that hold a value in at least --min-points rows, so
a metric added or renamed in Rust is checked without touching this file.

Usage: check_tensorboard.py RUN_DIR [--min-points N]
Needs the `tensorboard` package (.ci/run installs it in a virtualenv).
"""
import argparse
import csv
import math
import sys

from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

# Bookkeeping columns of metrics.csv that are the x axis, not scalars.
NOT_SCALARS = {"samples", "updates", "version", "wall_s"}
# Scalars every training run must log, whatever its configuration.
CORE = ["losses/policy_loss", "losses/value_loss", "losses/kl", "charts/amd"]


def expected(run_dir, min_points):
    """The metrics.csv columns with a finite value in at least min_points rows."""
    with open(f"{run_dir}/metrics.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    cols = [c for c in (rows[0].keys() if rows else []) if c not in NOT_SCALARS]

    def finite(v):
        try:
            return math.isfinite(float(v))
        except (TypeError, ValueError):
            return False

    return [c for c in cols if sum(finite(r[c]) for r in rows) >= min_points]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("run_dir")
    ap.add_argument("--min-points", type=int, default=2)
    args = ap.parse_args()
    acc = EventAccumulator(f"{args.run_dir}/tb", size_guidance={"scalars": 0})
    acc.Reload()
    tags = set(acc.Tags().get("scalars", []))
    required = expected(args.run_dir, args.min_points)
    problems = [f"metrics.csv has no values for {c}" for c in CORE if c not in required]
    for tag in required:
        if tag not in tags:
            problems.append(f"missing scalar {tag}")
            continue
        events = acc.Scalars(tag)
        if len(events) < args.min_points:
            problems.append(f"{tag}: {len(events)} points, expected at least {args.min_points}")
        if any(not math.isfinite(e.value) for e in events):
            problems.append(f"{tag}: non-finite value")
        steps = [e.step for e in events]
        if steps != sorted(steps):
            problems.append(f"{tag}: steps not increasing")
    per_size = sorted(t for t in tags if "_agents_" in t)
    print(f"tensorboard read {len(tags)} scalar tags from {args.run_dir}/tb, "
          f"{len(required)} expected from metrics.csv "
          f"({len(acc.Scalars('losses/kl')) if 'losses/kl' in tags else 0} points each); "
          f"per team size: {', '.join(per_size) or 'none'}")
    if problems:
        print("\n".join(problems), file=sys.stderr)
        sys.exit(1)
    print("tensorboard check passed")


if __name__ == "__main__":
    main()

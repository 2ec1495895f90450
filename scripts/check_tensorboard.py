#!/usr/bin/env python3
"""Reads a run directory's TensorBoard event files with TensorBoard's own
reader and checks that the training scalars are there, finite and in order.

Usage: check_tensorboard.py RUN_DIR [--min-points N]
Needs the `tensorboard` package (.ci/run installs it in a virtualenv).
"""
import argparse
import math
import sys

from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

REQUIRED = [
    "losses/policy_loss",
    "losses/value_loss",
    "losses/kl",
    "losses/beta",
    "losses/entropy",
    "losses/explained_variance",
    "losses/icm_inverse",
    "losses/icm_forward",
    "charts/intrinsic_reward",
    "charts/samples_per_s",
    "charts/policy_lag_mean",
    "charts/stage",
    "charts/amd",
    "charts/success_rate",
    "charts/episode_length",
]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("run_dir")
    ap.add_argument("--min-points", type=int, default=2)
    args = ap.parse_args()
    acc = EventAccumulator(f"{args.run_dir}/tb", size_guidance={"scalars": 0})
    acc.Reload()
    tags = set(acc.Tags().get("scalars", []))
    problems = []
    for tag in REQUIRED:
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
    print(f"tensorboard read {len(tags)} scalar tags from {args.run_dir}/tb "
          f"({len(acc.Scalars('losses/kl')) if 'losses/kl' in tags else 0} points each); "
          f"per team size: {', '.join(per_size) or 'none'}")
    if problems:
        print("\n".join(problems), file=sys.stderr)
        sys.exit(1)
    print("tensorboard check passed")


if __name__ == "__main__":
    main()

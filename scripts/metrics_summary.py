#!/usr/bin/env python3
"""Summaries of a run's metrics.csv that the README quotes.

  python3 scripts/metrics_summary.py runs/table1/metrics.csv [--block 1000000] [--from 3000000 --to 4000000]

Per block of trained samples: success rate and AMD of the training
episodes that ended in it (each update's value weighted by its episode
count), the curriculum stage and the policy entropy at the block's last
update, and the mean of `losses/progress` over the block's updates (the
move-level loss towards the planner's direction; 0 in runs without it). Then, over updates with `--from < samples <= --to`, the mean AMD per
team size (`charts/amd_agents_<k>`, updates where that size finished an
episode), and where the run logged them (`ppo.oracle_baseline`) the mean
explained variances of the lone returns by the critic alone and by the
fitted baseline, with the mean share of the critic's residual variance
the baseline leaves ((1 - baseline) / (1 - critic) per update). Standard
library only.
"""
import argparse
import csv


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("metrics")
    p.add_argument("--block", type=float, default=1_000_000)
    p.add_argument("--from", dest="lo", type=float, default=None)
    p.add_argument("--to", dest="hi", type=float, default=float("inf"))
    a = p.parse_args()
    with open(a.metrics, newline="") as f:
        rows = list(csv.DictReader(f))
    num = lambda r, k: float(r[k]) if r.get(k) not in (None, "") else 0.0

    blocks = {}
    for r in rows:
        b = int(num(r, "samples") // a.block)
        e = num(r, "charts/episodes")
        acc = blocks.setdefault(b, [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0])
        acc[0] += e
        acc[1] += e * num(r, "charts/success_rate")
        acc[2] += e * num(r, "charts/amd")
        acc[3] = num(r, "charts/stage")
        acc[4] = num(r, "losses/entropy")
        acc[5] += num(r, "losses/progress")
        acc[6] += 1
    print("block_end_samples,episodes,success_rate,amd,stage,entropy,progress")
    for b in sorted(blocks):
        e, s, amd, stage, ent, prog, n = blocks[b]
        if e > 0:
            print(
                f"{(b + 1) * a.block:.0f},{e:.0f},{s / e:.4f},{amd / e:.1f},{stage:.0f},{ent:.3f},"
                f"{prog / max(n, 1):.3f}"
            )

    if a.lo is not None:
        print(f"team size mean AMD over {a.lo:.0f} < samples <= {a.hi:.0f}")
        for k in range(1, 11):
            col = f"charts/amd_agents_{k}"
            if rows and col not in rows[0]:
                break
            vals = [num(r, col) for r in rows if a.lo < num(r, "samples") <= a.hi and num(r, col) > 0]
            if vals:
                print(f"agents {k}: {sum(vals) / len(vals):.1f} ({len(vals)} updates)")
        pairs = [
            (float(r["losses/alone_explained_variance"]), float(r["losses/baseline_explained_variance"]))
            for r in rows
            if a.lo < num(r, "samples") <= a.hi
            and r.get("losses/alone_explained_variance") not in (None, "", "nan", "NaN")
            and r.get("losses/baseline_explained_variance") not in (None, "", "nan", "NaN")
        ]
        if pairs:
            n = len(pairs)
            critic = sum(c for c, _ in pairs) / n
            fitted = sum(b for _, b in pairs) / n
            left = sum((1 - b) / (1 - c) for c, b in pairs if c < 1) / n
            print(
                f"lone returns explained: critic {critic:.4f}, oracle baseline {fitted:.4f}; "
                f"residual left by the baseline {left:.3f} of the critic's ({n} updates)"
            )


if __name__ == "__main__":
    main()

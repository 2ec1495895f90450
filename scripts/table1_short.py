#!/usr/bin/env python3
"""Table I in short from a `learner eval --compare ... --out DIR` run:
per cell the best online planner, the best policy of every other kind, and
the oracle, each with its AMD (mean +- 95% CI) and its paired difference
against the run's reference.

    python3 scripts/table1_short.py results/table1-test/compare.csv
    python3 scripts/table1_short.py --by-policy results/table1-test/compare.csv

With --by-policy: one row per policy and a column per cell, three tables
(AMD, paired difference against the reference, share of the coordinated ->
oracle gap closed).
"""
import csv
import sys


def main(path):
    rows = list(csv.DictReader(open(path)))
    ref = rows[0]["reference"]
    cells = []
    for r in rows:
        key = (int(r["agents"]), r["map_kind"])
        if key not in cells:
            cells.append(key)
    present = {r["kind"] for r in rows}
    kinds = [k for k in ("planner", "hybrid", "learned", "goal-level", "oracle") if k in present]
    print("| agents | map | " + " | ".join(k if k == "oracle" else f"best {k}" for k in kinds) + " |")
    print("|---:|:---|" + "---:|" * len(kinds))
    for a, m in cells:
        out = []
        for k in kinds:
            cand = [r for r in rows if int(r["agents"]) == a and r["map_kind"] == m and r["kind"] == k]
            if not cand:
                out.append("–")
                continue
            best = min(cand, key=lambda r: float(r["amd_mean"]))
            text = f"`{best['policy']}` {float(best['amd_mean']):.1f} ± {float(best['amd_ci95']):.1f}"
            if best["amd_diff"]:
                text += f" ({float(best['amd_diff']):+.1f} ± {float(best['amd_diff_ci95']):.1f})"
            if int(best["failures"]):
                text += f", {best['failures']} failed"
            out.append(text)
        print(f"| {a} | {m} | " + " | ".join(out) + " |")
    print(f"\nIn brackets: paired difference against `{ref}` (same seeds, mean ± 95% t-interval).")


def by_policy(path):
    rows = list(csv.DictReader(open(path)))
    ref = rows[0]["reference"]
    cells, policies = [], []
    for r in rows:
        key = (int(r["agents"]), r["map_kind"])
        if key not in cells:
            cells.append(key)
        if (r["policy"], r["kind"]) not in policies:
            policies.append((r["policy"], r["kind"]))
    cells.sort()
    at = {(r["policy"], int(r["agents"]), r["map_kind"]): r for r in rows}
    head = "| policy | kind | " + " | ".join(f"{m} {a}" for a, m in cells) + " |"
    rule = "|:---|:---|" + "---:|" * len(cells)

    def table(title, fmt):
        print(title + "\n")
        print(head)
        print(rule)
        for p, k in policies:
            print(f"| `{p}` | {k} | " + " | ".join(fmt(at.get((p, a, m))) for a, m in cells) + " |")
        print()

    def amd(r):
        text = f"{float(r['amd_mean']):.1f} ± {float(r['amd_ci95']):.1f}"
        return f"**{text}**" if r["best_online"] == "True" else text

    def diff(r):
        if not r["amd_diff"]:
            return "reference"
        return f"{float(r['amd_diff']):+.1f} ± {float(r['amd_diff_ci95']):.1f}"

    def gap(r):
        return f"{100 * float(r['gap_closed']):.0f}%" if r["gap_closed"] else "–"

    table("AMD (mean ± 95% CI; **bold**: the best online policy of the cell)", amd)
    table(f"Paired AMD difference against `{ref}` (mean ± 95% t-interval over the seeds)", diff)
    table("Share of the coordinated -> oracle gap closed, in AMD", gap)


if __name__ == "__main__":
    if sys.argv[1] == "--by-policy":
        by_policy(sys.argv[2])
    else:
        main(sys.argv[1])

#!/usr/bin/env bash
# The sweep that chose the planners' defaults, on the development split
# (seeds 1,000,000,000..1,000,000,099; never the test split):
#   bash scripts/planner_sweep.sh [LEARNER]   (default target/release/learner)
# (The assignment rows before the last block ran before the leftover rule
# existed, when its agents left over shared a cluster: they say so.)
# Prints one line per setting: AMD per cell (maze/office x 1-4 agents) and
# the mean over the six multi-agent cells. docs/planners.md has the result.
set -euo pipefail
learner=${1:-target/release/learner}
out=$(mktemp -d)
trap 'rm -rf "$out"' EXIT
row() {
  local tag=$1; shift
  "$learner" eval --split dev --episodes 100 "$@" --out "$out/$tag" >/dev/null 2>&1
  python3 - "$out/$tag/summary.csv" "$tag" <<'PY'
import csv, sys
rows = list(csv.DictReader(open(sys.argv[1])))
d = {(r["map_kind"], r["agents"]): float(r["amd_mean"]) for r in rows}
keys = [(m, a) for a in "1234" for m in ("maze", "office")]
multi = sum(d[k] for k in keys if k[1] != "1") / 6
print(f"{sys.argv[2]:<40}" + " ".join(f"{d[k]:6.1f}" for k in keys) + f"   {multi:6.2f}")
PY
}
echo "setting                                  maze1 offi1  maze2 offi2  maze3 offi3  maze4 offi4   multi-agent mean"
for t in gain order; do row "minpos tie=$t" --policy minpos --planner-tie-break "$t"; done
for t in order gain; do row "nearest tie=$t" --policy nearest --planner-tie-break "$t"; done
for b in 0.25 1 2 4; do
  for r in 1 2 3; do
    for t in gain order; do
      row "utility beta=$b range=$r tie=$t" --policy utility --planner-beta "$b" --planner-range "$r" --planner-tie-break "$t"
    done
  done
done
for c in 1 2 4 6 8 12 16; do
  for t in gain order; do
    row "assignment cluster=$c tie=$t" --policy assignment --planner-cluster "$c" --planner-tie-break "$t" --planner-leftover share
  done
done
# The gain weight of assignment's cost (path length - beta x gain of the
# cluster), with the gain tie-break, at the cluster sizes around the best.
for b in 0.25 0.5 1 2; do
  for c in 4 8 16; do
    row "assignment beta=$b cluster=$c tie=gain" --policy assignment --planner-beta "$b" --planner-cluster "$c" --planner-tie-break gain --planner-leftover share
  done
done
# tour: cluster size and the weight of the longest route (beta 0: the
# team's total length alone), gain tie-break; then the order tie-break at
# the sizes around the best.
for c in 1 2 3 4 5 6 8 16; do
  row "tour beta=0 cluster=$c tie=gain" --policy tour --planner-beta 0 --planner-cluster "$c" --planner-tie-break gain
done
for b in 0.25 0.5 1 4; do
  for c in 3 4 8; do
    row "tour beta=$b cluster=$c tie=gain" --policy tour --planner-beta "$b" --planner-cluster "$c" --planner-tie-break gain
  done
done
for c in 2 5; do
  row "tour beta=0.25 cluster=$c tie=gain" --policy tour --planner-beta 0.25 --planner-cluster "$c" --planner-tie-break gain
done
for c in 3 4 8 16; do
  for b in 0 0.25; do
    row "tour beta=$b cluster=$c tie=order" --policy tour --planner-beta "$b" --planner-cluster "$c" --planner-tie-break order
  done
done
# The gain margin (gain+M: the gain move only where it reveals at least M
# cells more than the order move), then assignment's cluster size and tour
# with gain+1.
for p in assignment utility minpos; do
  extra=()
  if [ "$p" = assignment ]; then extra=(--planner-leftover share); fi
  for t in gain+1 gain+2 gain+3 gain+4 gain+6 gain+9; do
    row "$p tie=$t" --policy "$p" --planner-tie-break "$t" "${extra[@]}"
  done
done
for c in 2 4 6 12 16; do
  row "assignment cluster=$c tie=gain+1" --policy assignment --planner-cluster "$c" --planner-tie-break gain+1 --planner-leftover share
done
for c in 3 4 5; do
  row "tour cluster=$c tie=gain+1" --policy tour --planner-cluster "$c" --planner-tie-break gain+1
done
row "nearest tie=gain+1" --policy nearest --planner-tie-break gain+1
row "nearest-goal tie=gain+1" --policy nearest-goal --planner-tie-break gain+1
# What the agents an assignment leaves over do (more agents than clusters):
# share a team-mate's cluster (the rule of every row above) or wait (the
# idle rule) until the next re-assignment; at cluster sizes and tie-breaks
# around the defaults.
for l in share wait; do
  for c in 4 8 16; do
    for t in gain+1 gain order; do
      row "assignment leftover=$l cluster=$c tie=$t" --policy assignment --planner-leftover "$l" --planner-cluster "$c" --planner-tie-break "$t"
    done
  done
done

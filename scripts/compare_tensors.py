#!/usr/bin/env python3
"""Which tensors two goal-policy weight files share byte for byte: the
team network's (`policy.*` but not `policy.alone.*`) and the lone
network's (`policy.alone.*`), as the fine-tunes' RUN.txt report them.

    python3 scripts/compare_tensors.py models/table1-goals/model.safetensors \
        runs/goals-mixr-s1/checkpoints/ckpt-0000000147/model.safetensors

Reads the safetensors layout itself (an 8-byte little-endian header
length, a JSON header of names and byte offsets, the data), so it needs
no package. A tensor the second file lacks counts as changed.
"""
import json
import struct
import sys


def tensors(path):
    with open(path, "rb") as f:
        raw = f.read()
    if len(raw) < 8:
        sys.exit(f"{path}: not a safetensors file (shorter than its header length)")
    n = struct.unpack("<Q", raw[:8])[0]
    try:
        header = json.loads(raw[8 : 8 + n])
    except ValueError as e:
        sys.exit(f"{path}: not a safetensors file ({e})")
    data = raw[8 + n :]
    return {k: data[v["data_offsets"][0] : v["data_offsets"][1]] for k, v in header.items() if k != "__metadata__"}


def main(argv):
    if len(argv) != 2:
        sys.exit(__doc__)
    a, b = tensors(argv[0]), tensors(argv[1])
    team = [k for k in a if k.startswith("policy.") and not k.startswith("policy.alone.")]
    alone = [k for k in a if k.startswith("policy.alone.")]
    same = sum(a[k] == b.get(k) for k in team)
    changed = sum(a[k] != b.get(k) for k in alone)
    print(f"team tensors identical: {same} of {len(team)}; lone tensors changed: {changed} of {len(alone)}")


if __name__ == "__main__":
    main(sys.argv[1:])

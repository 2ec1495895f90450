#!/usr/bin/env python3
"""PyTorch peer of cmappo's `vin` network preset, for `learner bench nets`.

The `vin` policy (nn/src/nets.rs `VinNet`, nn/src/ops/vi.rs): input 5 x H x W
(the five planes, the map's own frame), conv 16 @ 3x3 padding 1, conv 16 @
3x3 padding 1 (ReLU after each), a 1 x 1 conv to a reward map R; value
iteration with A = 4 channels and K = 30 steps: P = conv(R, Wr) + b (3x3,
padding 1), V = max_a P, then K times Q = P + conv(V, Wv), V = max_a Q (the
last step keeps Q); the readout at the agent's cell (the first 1 of the self
plane): Q there (A values), V at its four neighbours (zero beyond the edge),
the 16 conv features there; one hidden layer of 64 (ReLU) and 4 logits.
`--iterations 60 --discounted` is the `vin-far` preset: the kernel on V of
channel a is sigmoid(d_a) * softmax(Wv_a) over its nine taps. The
value network is the `grid` preset's (bench/torch_grid_net.py).
`--max-plus --iterations 60` is the `vin-path` preset (nn/src/nets.rs
`PathNet`, nn/src/ops/path.rs): the same two convs, a 1 x 1 conv to a goal
map G = -2K sigmoid(-u) and a cost map C = softplus(u') + 0.05, K steps of
V = max(G, max over the four neighbours of V - C), the readout d = V at the
four neighbours (the cell itself beyond the edge) minus V at the agent's
cell, divided by C at the cell, clamped to +-4, and logits alpha d + head(relu(f1(d))) with a hidden
layer of 32. `--walls` (the `vin-path-walls` preset) adds 1000 to C on the
known-wall plane, puts G at its floor -2K on the known-wall and self
planes (goals are cells to enter) and keeps the self plane out of the
convolutions (the maps read the map, not the agent). `--converge` (the `vin-path-far` preset, with `--walls
--iterations 200 --bounded-cost`) runs the recurrence until no value
changes, at most max(K, H x W) steps (the goal range stays 2K), and
`--bounded-cost` makes C = 0.05 + 1.95 sigmoid(u'). With `--path-critic` (the `vin-path-critic` preset) the value
network is one too: its own convs, maps and recurrence, then V at the cell
/ 2K, the four clamped differences and the mean of the conv features over
the grid, FC 64 (ReLU) and one output. This script
times the same four operations as the Rust benchmark: policy inference at
batch 1 and 64 (with sampling), one policy minibatch step (PPO-KL surrogate
with entropy bonus, gradient clipping, Adam) and one value minibatch step at
minibatch 256.

  python3 -m venv target/venv-torch && target/venv-torch/bin/pip install torch numpy
  target/venv-torch/bin/python bench/torch_vin_net.py --threads 1 --json
"""
import argparse
import os
import sys

import torch
from torch import nn
from torch.nn import functional as F

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from torch_grid_net import emit, grid_net, obs, time_ops  # noqa: E402


class VinNet(nn.Module):
    def __init__(self, channels: int = 5, features: int = 16, actions: int = 4,
                 iterations: int = 30, hidden: int = 64, discounted: bool = False):
        super().__init__()
        self.c1 = nn.Conv2d(channels, features, 3, padding=1)
        self.c2 = nn.Conv2d(features, features, 3, padding=1)
        self.reward = nn.Conv2d(features, 1, 1)
        self.wr = nn.Conv2d(1, actions, 3, padding=1)
        self.wv = nn.Conv2d(1, actions, 3, padding=1, bias=False)
        self.discount = nn.Parameter(torch.full((actions,), 4.0)) if discounted else None
        self.f1 = nn.Linear(actions + 4 + features, hidden)
        self.head = nn.Linear(hidden, 4)
        self.iterations = iterations

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, _, h, w = x.shape
        # With --walls the convolutions do not see the self plane.
        planes = torch.cat([torch.zeros_like(x[:, :1]), x[:, 1:]], 1) if self.walls else x
        feat = F.relu(self.c2(F.relu(self.c1(planes))))
        r = self.reward(feat)
        p = self.wr(r)
        v = p.max(1, keepdim=True).values
        q = p
        wv = self.wv.weight
        if self.discount is not None:
            a = wv.shape[0]
            wv = (torch.sigmoid(self.discount)[:, None]
                  * torch.softmax(wv.reshape(a, 9), 1)).reshape(a, 1, 3, 3)
        for k in range(self.iterations):
            q = p + F.conv2d(v, wv, padding=1)
            if k + 1 < self.iterations:
                v = q.max(1, keepdim=True).values
        pos = x[:, 0].flatten(1).argmax(1)
        rows = torch.arange(b)
        q_here = q.flatten(2)[rows, :, pos]
        vpad = F.pad(q.max(1).values, (1, 1, 1, 1))
        y, xx = pos // w + 1, pos % w + 1
        around = torch.stack([vpad[rows, y - 1, xx], vpad[rows, y + 1, xx],
                              vpad[rows, y, xx - 1], vpad[rows, y, xx + 1]], 1)
        feat_here = feat.flatten(2)[rows, :, pos]
        z = F.relu(self.f1(torch.cat([q_here, around, feat_here], 1)))
        return self.head(z)


class PathNet(nn.Module):
    def __init__(self, channels: int = 5, features: int = 16, iterations: int = 60,
                 hidden: int = 32, walls: bool = False, converge: bool = False,
                 bounded_cost: bool = False):
        super().__init__()
        self.bounded_cost = bounded_cost
        self.walls = walls
        self.converge = converge
        self.c1 = nn.Conv2d(channels, features, 3, padding=1)
        self.c2 = nn.Conv2d(features, features, 3, padding=1)
        self.maps = nn.Conv2d(features, 2, 1)
        self.alpha = nn.Parameter(torch.full((1,), 2.0))
        self.f1 = nn.Linear(4, hidden)
        self.head = nn.Linear(hidden, 4)
        self.iterations = iterations

    def torso(self, x: torch.Tensor):
        """Features, V at the agent's cell (b,) and at its neighbours (b, 4)."""
        b, _, h, w = x.shape
        # With --walls the convolutions do not see the self plane.
        planes = torch.cat([torch.zeros_like(x[:, :1]), x[:, 1:]], 1) if self.walls else x
        feat = F.relu(self.c2(F.relu(self.c1(planes))))
        u = self.maps(feat)
        g = -2.0 * self.iterations * torch.sigmoid(-u[:, 0])
        if self.bounded_cost:
            c = 0.05 + 1.95 * torch.sigmoid(u[:, 1])
        else:
            c = F.softplus(u[:, 1]) + 0.05
        if self.walls:
            c = c + 1000.0 * x[:, 2]
            # Goals are cells to enter: the floor on a known wall and on
            # the agent's own cell.
            far = torch.maximum(torch.sigmoid(-u[:, 0]), torch.maximum(x[:, 2], x[:, 0]))
            g = -2.0 * self.iterations * far
        v = g
        steps = max(self.iterations, h * w) if self.converge else self.iterations
        for _ in range(steps):
            p = F.pad(v, (1, 1, 1, 1), value=-1e30)
            m = torch.maximum(torch.maximum(p[:, :-2, 1:-1], p[:, 2:, 1:-1]),
                              torch.maximum(p[:, 1:-1, :-2], p[:, 1:-1, 2:]))
            new = torch.maximum(g, m - c)
            settled = self.converge and torch.equal(new, v)
            v = new
            if settled:
                break
        pos = x[:, 0].flatten(1).argmax(1)
        rows = torch.arange(b)
        y, xx = pos // w, pos % w
        flat = v.flatten(1)
        here = flat[rows, pos]
        up = torch.where(y > 0, pos - w, pos)
        down = torch.where(y + 1 < h, pos + w, pos)
        left = torch.where(xx > 0, pos - 1, pos)
        right = torch.where(xx + 1 < w, pos + 1, pos)
        around = torch.stack([flat[rows, up], flat[rows, down], flat[rows, left],
                              flat[rows, right]], 1)
        cost_here = c.flatten(1)[rows, pos]
        return feat, here, around, cost_here

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        _, here, around, cost_here = self.torso(x)
        d = ((around - here[:, None]) / cost_here[:, None]).clamp(-4.0, 4.0)
        return self.head(F.relu(self.f1(d))) + self.alpha * d


class PathValueNet(PathNet):
    def __init__(self, features: int = 16, iterations: int = 60, walls: bool = False,
                 converge: bool = False, bounded_cost: bool = False):
        super().__init__(features=features, iterations=iterations, walls=walls,
                         converge=converge, bounded_cost=bounded_cost)
        self.f1 = nn.Linear(1 + 4 + features, 64)
        self.head = nn.Linear(64, 1)
        del self.alpha

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        feat, here, around, cost_here = self.torso(x)
        d = ((around - here[:, None]) / cost_here[:, None]).clamp(-4.0, 4.0)
        z = torch.cat([here[:, None] / (2.0 * self.iterations), d, feat.mean((2, 3))], 1)
        return self.head(F.relu(self.f1(z)))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--height", type=int, default=20)
    p.add_argument("--width", type=int, default=20)
    p.add_argument("--iterations", type=int, default=30)
    p.add_argument("--discounted", action="store_true")
    p.add_argument("--max-plus", action="store_true")
    p.add_argument("--path-critic", action="store_true")
    p.add_argument("--walls", action="store_true")
    p.add_argument("--converge", action="store_true")
    p.add_argument("--bounded-cost", action="store_true")
    p.add_argument("--seconds", type=float, default=3.0)
    p.add_argument("--json", action="store_true")
    a = p.parse_args()
    torch.set_num_threads(a.threads)
    torch.manual_seed(1)
    if a.max_plus:
        policy = PathNet(iterations=a.iterations, walls=a.walls, converge=a.converge,
                         bounded_cost=a.bounded_cost)
    else:
        policy = VinNet(iterations=a.iterations, discounted=a.discounted)
    if a.path_critic:
        value = PathValueNet(iterations=a.iterations, walls=a.walls, converge=a.converge,
                         bounded_cost=a.bounded_cost)
    else:
        value = grid_net(a.height, a.width, 1, 5)
    out = time_ops(policy, value, lambda n: obs(n, 5, a.height, a.width), a.seconds)
    emit(out, a.threads, a.json)


if __name__ == "__main__":
    main()

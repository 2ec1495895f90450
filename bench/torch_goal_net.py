#!/usr/bin/env python3
"""PyTorch peer of cmappo's `goals` network preset, for `learner bench nets`.

The goal-level policy (nn/src/goalnet.rs `GoalNet`): tokens are 16
candidates of 10 features and 4 agents of 8 features; each kind embedded
by its own Linear(10 or 8, 32) + ReLU; two pre-norm Transformer blocks (LayerNorm, a
Linear(32, 96) to q, k, v, 2-head self-attention over all 20 tokens with a
key mask, Linear(32, 32) back, residual; LayerNorm, Linear(32, 64) + ReLU,
Linear(64, 32), residual); a final LayerNorm; per candidate token
Linear(32, 32) + ReLU and Linear(32, 1): one logit per candidate. The
value network is the `grid` preset's on the five 20 x 20 planes
(bench/torch_grid_net.py). This script times the same operations as the
Rust benchmark: policy inference at batch 1 and 64 decisions (with
sampling), one policy minibatch step at minibatch 256 decisions (PPO-KL
surrogate with entropy bonus, gradient clipping, Adam) and one value
minibatch step at minibatch 256. With --patch-len P (`goals-patch`: 162,
the 9 x 9 window's free and unknown cells) each candidate's embedding is
ReLU(Linear(10, 32)(features) + Linear(P, 32, no bias)(patch)), the
patches random 0/1 cells.

  python3 -m venv target/venv-torch && target/venv-torch/bin/pip install torch numpy
  target/venv-torch/bin/python bench/torch_goal_net.py --threads 1 --json
"""
import argparse
import os
import sys

import torch
from torch import nn
from torch.nn import functional as F

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from torch_grid_net import emit, grid_net, obs, samples_per_s  # noqa: E402

CANDS, AGENTS, GOAL_FEATURES, AGENT_FEATURES = 16, 4, 10, 8


class Block(nn.Module):
    def __init__(self, width: int, heads: int, ffn: int):
        super().__init__()
        self.norm1 = nn.LayerNorm(width)
        self.qkv = nn.Linear(width, 3 * width)
        self.out = nn.Linear(width, width)
        self.norm2 = nn.LayerNorm(width)
        self.ff1 = nn.Linear(width, ffn)
        self.ff2 = nn.Linear(ffn, width)
        self.heads = heads

    def forward(self, x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        b, t, d = x.shape
        qkv = self.qkv(self.norm1(x)).view(b, t, 3, self.heads, d // self.heads)
        q, k, v = qkv.permute(2, 0, 3, 1, 4)
        att = F.scaled_dot_product_attention(q, k, v, attn_mask=mask[:, None, None, :])
        x = x + self.out(att.transpose(1, 2).reshape(b, t, d))
        return x + self.ff2(F.relu(self.ff1(self.norm2(x))))


class GoalNet(nn.Module):
    def __init__(self, width: int = 32, heads: int = 2, layers: int = 2, ffn: int = 64,
                 patch_len: int = 0):
        super().__init__()
        self.cand = nn.Linear(GOAL_FEATURES, width)
        self.cand_patch = nn.Linear(patch_len, width, bias=False) if patch_len else None
        self.agent = nn.Linear(AGENT_FEATURES, width)
        self.blocks = nn.ModuleList(Block(width, heads, ffn) for _ in range(layers))
        self.norm = nn.LayerNorm(width)
        self.score1 = nn.Linear(width, width)
        self.score2 = nn.Linear(width, 1)

    def forward(self, cands, agents, mask, patches=None):
        c = cands.shape[1]
        ec = self.cand(cands)
        if self.cand_patch is not None:
            ec = ec + self.cand_patch(patches)
        x = torch.cat([F.relu(ec), F.relu(self.agent(agents))], 1)
        for blk in self.blocks:
            x = blk(x, mask)
        h = self.norm(x[:, :c])
        logits = self.score2(F.relu(self.score1(h))).squeeze(-1)
        return logits.masked_fill(~mask[:, :c], -1e9)


def decisions(n: int, patch_len: int = 0):
    """A batch of n decisions of uniform random features, every token real
    (and, with patch_len, random 0/1 patches)."""
    x = (torch.rand(n, CANDS, GOAL_FEATURES), torch.rand(n, AGENTS, AGENT_FEATURES),
         torch.ones(n, CANDS + AGENTS, dtype=torch.bool))
    if patch_len:
        x = x + (torch.randint(0, 2, (n, CANDS, patch_len)).float(),)
    return x


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--height", type=int, default=20)
    p.add_argument("--width", type=int, default=20)
    p.add_argument("--seconds", type=float, default=3.0)
    p.add_argument("--channels", type=int, default=5,
                   help="critic input planes (6 for goals-privileged)")
    p.add_argument("--patch-len", type=int, default=0,
                   help="features of each candidate's patch (goals-patch: 162)")
    p.add_argument("--json", action="store_true")
    a = p.parse_args()
    torch.set_num_threads(a.threads)
    torch.manual_seed(1)
    policy = GoalNet(patch_len=a.patch_len)
    value = grid_net(a.height, a.width, 1, a.channels)
    p_opt = torch.optim.Adam(policy.parameters(), lr=3e-4)
    v_opt = torch.optim.Adam(value.parameters(), lr=1e-3)
    out = {}
    for b in (1, 64):
        x = decisions(b, a.patch_len)

        def infer(x=x):
            with torch.no_grad():
                torch.multinomial(F.softmax(policy(*x), dim=-1), 1)

        out[f"policy_inference_b{b}"] = samples_per_s(infer, b, a.seconds)

    mb = 256
    x = decisions(mb, a.patch_len)
    actions = torch.randint(0, CANDS, (mb, 1))
    behaviour = F.log_softmax(torch.randn(mb, CANDS), dim=-1)
    adv, ret = torch.randn(mb), torch.randn(mb)

    def policy_step():
        logp = F.log_softmax(policy(*x), dim=-1)
        ratio = (logp.gather(1, actions) - behaviour.gather(1, actions)).squeeze(1).exp()
        kl = (behaviour.exp() * (behaviour - logp)).sum(-1)
        ent = -(logp.exp() * logp).sum(-1)
        loss = -(ratio * adv - kl).mean() - 0.001 * ent.mean()
        p_opt.zero_grad()
        loss.backward()
        nn.utils.clip_grad_norm_(policy.parameters(), 0.5)
        p_opt.step()

    out[f"policy_update_mb{mb}"] = samples_per_s(policy_step, mb, a.seconds)
    planes = obs(mb, a.channels, a.height, a.width)

    def value_step():
        loss = (value(planes).squeeze(1) - ret).pow(2).mean()
        v_opt.zero_grad()
        loss.backward()
        nn.utils.clip_grad_norm_(value.parameters(), 0.5)
        v_opt.step()

    out[f"value_update_mb{mb}"] = samples_per_s(value_step, mb, a.seconds)
    emit(out, a.threads, a.json)


if __name__ == "__main__":
    main()

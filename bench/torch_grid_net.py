#!/usr/bin/env python3
"""PyTorch peer of cmappo's `grid` network preset, for `learner bench nets`.

The `grid` preset (common/src/nets.rs): input 5 x H x W (one-hot cells plus
own / other agents; 6 x H x W for `ego-frontier`, `--channels 6`), conv 16
@ 3x3 stride 2 padding 1, conv 32 @ 3x3 stride 2 padding 1, one
hidden layer of 128, a head (4 logits for the policy, 1 for the value); ReLU
after every layer but the head. This script times the same four operations
as the Rust benchmark: policy inference at batch 1 and 64 (with sampling),
one policy minibatch step (PPO-KL surrogate with entropy bonus, gradient
clipping, Adam) and one value minibatch step at minibatch 256.

  python3 -m venv target/venv-torch && target/venv-torch/bin/pip install torch numpy
  target/venv-torch/bin/python bench/torch_grid_net.py --threads 2 --json
"""
import argparse
import json
import time

import torch
from torch import nn
from torch.nn import functional as F


def grid_net(h: int, w: int, out: int, channels: int = 5) -> nn.Sequential:
    def after(n: int) -> int:
        return (n + 2 * 1 - 3) // 2 + 1

    oh, ow = after(after(h)), after(after(w))
    return nn.Sequential(
        nn.Conv2d(channels, 16, 3, 2, padding=1), nn.ReLU(),
        nn.Conv2d(16, 32, 3, 2, padding=1), nn.ReLU(),
        nn.Flatten(),
        nn.Linear(32 * oh * ow, 128), nn.ReLU(),
        nn.Linear(128, out),
    )


def samples_per_s(step, batch: int, seconds: float) -> float:
    for _ in range(5):
        step()
    done, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        step()
        done += batch
    return done / (time.perf_counter() - t0)


def obs(n: int, channels: int, h: int, w: int) -> torch.Tensor:
    """A batch of random 0/1 planes (a quarter of the cells set)."""
    return (torch.rand(n, channels, h, w) < 0.25).float()


def time_ops(policy: nn.Module, value: nn.Module, obs, seconds: float) -> dict:
    """Samples/s of the four operations `learner bench nets` times: policy
    inference at batch 1 and 64 (with sampling), one policy minibatch step
    (PPO-KL surrogate with entropy bonus, gradient clipping, Adam) and one
    value minibatch step at minibatch 256. `obs(n)` makes a batch."""
    p_opt = torch.optim.Adam(policy.parameters(), lr=1e-3)
    v_opt = torch.optim.Adam(value.parameters(), lr=2e-3)

    out = {}
    for b in (1, 64):
        x = obs(b)

        def infer(x=x):
            with torch.no_grad():
                probs = F.softmax(policy(x), dim=-1)
                torch.multinomial(probs, 1)

        out[f"policy_inference_b{b}"] = samples_per_s(infer, b, seconds)

    mb = 256
    x, actions = obs(mb), torch.randint(0, 4, (mb, 1))
    behaviour = F.log_softmax(torch.randn(mb, 4), dim=-1)
    adv, ret = torch.randn(mb), torch.randn(mb)

    def policy_step():
        logp = F.log_softmax(policy(x), dim=-1)
        ratio = (logp.gather(1, actions) - behaviour.gather(1, actions)).squeeze(1).exp()
        kl = (behaviour.exp() * (behaviour - logp)).sum(1)
        entropy = -(logp.exp() * logp).sum(1)
        loss = -(ratio * adv).mean() + kl.mean() - 0.003 * entropy.mean()
        p_opt.zero_grad(set_to_none=True)
        loss.backward()
        nn.utils.clip_grad_norm_(policy.parameters(), 0.5)
        p_opt.step()

    def value_step():
        loss = (value(x).squeeze(1) - ret).pow(2).mean()
        v_opt.zero_grad(set_to_none=True)
        loss.backward()
        nn.utils.clip_grad_norm_(value.parameters(), 0.5)
        v_opt.step()

    out[f"policy_update_mb{mb}"] = samples_per_s(policy_step, mb, seconds)
    out[f"value_update_mb{mb}"] = samples_per_s(value_step, mb, seconds)
    return out


def emit(out: dict, threads: int, as_json: bool) -> None:
    """Prints the numbers, as one JSON line (what `learner bench nets`
    reads) or one per line."""
    out["threads"] = threads
    out["torch"] = torch.__version__
    if as_json:
        print(json.dumps(out))
    else:
        for k, v in out.items():
            print(f"{k}: {v:.0f} samples/s" if isinstance(v, float) else f"{k}: {v}")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--height", type=int, default=20)
    p.add_argument("--width", type=int, default=20)
    p.add_argument("--channels", type=int, default=5)
    p.add_argument("--seconds", type=float, default=3.0)
    p.add_argument("--json", action="store_true")
    a = p.parse_args()
    torch.set_num_threads(a.threads)
    torch.manual_seed(1)
    policy = grid_net(a.height, a.width, 4, a.channels)
    value = grid_net(a.height, a.width, 1, a.channels)
    out = time_ops(policy, value, lambda n: obs(n, a.channels, a.height, a.width), a.seconds)
    emit(out, a.threads, a.json)


if __name__ == "__main__":
    main()

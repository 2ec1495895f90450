"""PPO on cmappo's vector env, CleanRL style, one file (PyTorch).

One robot explores 8 x 8 offices (100-step episodes), small enough to learn
in minutes on a laptop CPU (the Table I size, 20 x 20, does not move in a
few minutes with this plain PPO: 0-12% success after 130,000 samples). The episode AMD (moves until
the map is explored, ``max_steps`` when the robot never finishes) is
printed as it falls.

    pip install torch                      # beside the cmappo wheel
    python python/examples/ppo_vector.py --seconds 300

This is an example of the Python interface, not the project's trainer (that
is ``learner train``, in Rust, with the paper's PPO-KL, ICM and curriculum).
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch
from torch import nn
from torch.distributions import Categorical

import cmappo


class Agent(nn.Module):
    def __init__(self, h: int, w: int) -> None:
        super().__init__()
        self.torso = nn.Sequential(
            nn.Conv2d(5, 32, 3, padding=1), nn.ReLU(),
            nn.Conv2d(32, 32, 3, stride=2, padding=1), nn.ReLU(),
            nn.Conv2d(32, 32, 3, stride=2, padding=1), nn.ReLU(),
            nn.Flatten(),
        )
        n = 32 * ((h + 3) // 4) * ((w + 3) // 4)
        self.pi = nn.Sequential(nn.Linear(n, 128), nn.ReLU(), nn.Linear(128, 4))
        self.v = nn.Sequential(nn.Linear(n, 128), nn.ReLU(), nn.Linear(128, 1))

    def forward(self, x: torch.Tensor):
        z = self.torso(x)
        return self.pi(z), self.v(z).squeeze(-1)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seconds", type=float, default=300)
    p.add_argument("--envs", type=int, default=32)
    p.add_argument("--steps", type=int, default=64, help="rollout length per env")
    p.add_argument("--map", default="office")
    p.add_argument("--height", type=int, default=8)
    p.add_argument("--width", type=int, default=8)
    p.add_argument("--stage", type=int, default=4)
    p.add_argument("--max-steps", type=int, default=100)
    p.add_argument("--lr", type=float, default=5e-4)
    p.add_argument("--gamma", type=float, default=0.99)
    p.add_argument("--gae-lambda", type=float, default=0.95)
    p.add_argument("--epochs", type=int, default=4)
    p.add_argument("--minibatches", type=int, default=4)
    p.add_argument("--clip", type=float, default=0.2)
    p.add_argument("--ent", type=float, default=0.01)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--threads", type=int, default=2)
    a = p.parse_args()
    torch.manual_seed(a.seed)
    torch.set_num_threads(a.threads)

    envs = cmappo.VectorEnv(
        a.envs, map_kind=a.map, height=a.height, width=a.width, stage=a.stage,
        max_steps=a.max_steps, seed=a.seed * 1_000_003,
    )
    h, w = envs.single_observation_space.shape[1:]
    agent = Agent(h, w)
    opt = torch.optim.Adam(agent.parameters(), lr=a.lr, eps=1e-5)

    n, t_len = a.envs, a.steps
    obs_buf = torch.zeros((t_len, n, 5, h, w))
    act_buf = torch.zeros((t_len, n), dtype=torch.long)
    logp_buf = torch.zeros((t_len, n))
    rew_buf = torch.zeros((t_len, n))
    done_buf = torch.zeros((t_len, n))
    val_buf = torch.zeros((t_len, n))

    obs, _ = envs.reset(seed=a.seed * 1_000_003)
    obs = torch.as_tensor(obs, dtype=torch.float32)
    # NEXT_STEP autoreset: the step after an episode's end is a reset step
    # whose action is ignored; it is masked out of the loss.
    valid_buf = torch.zeros((t_len, n))
    prev_done = np.zeros(n, bool)
    start, update, samples = time.time(), 0, 0
    amds: list[float] = []
    print(f"{'samples':>9} {'seconds':>8} {'episodes':>8} {'AMD':>7} {'success':>7}")
    while time.time() - start < a.seconds:
        for t in range(t_len):
            with torch.no_grad():
                logits, value = agent(obs)
            dist = Categorical(logits=logits)
            action = dist.sample()
            obs_buf[t], act_buf[t], logp_buf[t], val_buf[t] = obs, action, dist.log_prob(action), value
            valid_buf[t] = torch.as_tensor(~prev_done, dtype=torch.float32)
            nxt, rew, term, trunc, infos = envs.step(action.numpy().astype(np.uint8))
            done = term | trunc
            rew_buf[t] = torch.as_tensor(rew)
            done_buf[t] = torch.as_tensor(done, dtype=torch.float32)
            prev_done = done
            obs = torch.as_tensor(nxt, dtype=torch.float32)
            if "amd" in infos:
                amds.extend(infos["amd"][infos["_amd"]].tolist())
        samples += t_len * n
        with torch.no_grad():
            _, next_value = agent(obs)
            adv = torch.zeros_like(rew_buf)
            last = torch.zeros(n)
            for t in reversed(range(t_len)):
                nv = next_value if t == t_len - 1 else val_buf[t + 1]
                # A step that ended an episode bootstraps nothing (truncation
                # treated as an end: a simplification of this example).
                nonterm = 1.0 - done_buf[t]
                delta = rew_buf[t] + a.gamma * nv * nonterm - val_buf[t]
                last = delta + a.gamma * a.gae_lambda * nonterm * last
                adv[t] = last
            ret = adv + val_buf
        b_obs, b_act = obs_buf.reshape(-1, 5, h, w), act_buf.reshape(-1)
        b_logp, b_adv, b_ret = logp_buf.reshape(-1), adv.reshape(-1), ret.reshape(-1)
        b_valid = valid_buf.reshape(-1)
        idx = torch.nonzero(b_valid).squeeze(-1)
        for _ in range(a.epochs):
            perm = idx[torch.randperm(len(idx))]
            for j in torch.chunk(perm, a.minibatches):
                logits, v = agent(b_obs[j])
                dist = Categorical(logits=logits)
                ratio = (dist.log_prob(b_act[j]) - b_logp[j]).exp()
                ad = b_adv[j]
                ad = (ad - ad.mean()) / (ad.std(correction=0) + 1e-8)
                pg = -torch.min(ratio * ad, ratio.clamp(1 - a.clip, 1 + a.clip) * ad).mean()
                loss = pg + 0.5 * (v - b_ret[j]).pow(2).mean() - a.ent * dist.entropy().mean()
                opt.zero_grad()
                loss.backward()
                nn.utils.clip_grad_norm_(agent.parameters(), 0.5)
                opt.step()
        update += 1
        if update % 5 == 0 and amds:
            recent = amds[-50:]
            ok = np.mean([x < a.max_steps for x in recent])
            print(f"{samples:>9} {time.time() - start:>8.0f} {len(amds):>8} {np.mean(recent):>7.1f} {ok:>7.0%}")


if __name__ == "__main__":
    main()

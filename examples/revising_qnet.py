"""Reusing dbelief's operators inside your own ``nn.Module``.

A small Q-network that keeps its own belief: a :class:`~dbelief.core.update.BeliefUpdate` runs
the factored filter (paper Eq. 1) and the proposed revision ``Normalization(JeffreyRevision(b,
b*), b*)`` (Section III-D) with a learnable β and r over the whole sequence, then a head scores
the four actions from each step's revised belief and the observed heading and holding flag.
Its own loss, here imitation of the shortest-path action on the true state, trains the Q-head
*and* β, r (and the relaxed Jeffrey step's threshold and temperature) end to end, through the
whole recursion.

Run: ``python examples/revising_qnet.py`` (a few seconds on a CPU).
"""

from __future__ import annotations

import argparse

import torch
from omegaconf import OmegaConf
from torch import nn

from dbelief import BeliefUpdate, FactoredFilter, JeffreyNormalization, Knowledge
from dbelief.domains.fetch import FetchEnv
from dbelief.rl.trajectories import BehaviourPolicy, ShortestPathPolicy, collect
from dbelief.runtime.paths import CONF_DIR


class RevisingQNet(nn.Module):
    """Q-values ``(B, T, 4)`` from sequences of observations, with the belief revised each step.

    Args:
        fetch_map: the :class:`~dbelief.domains.fetch.grid.FetchMap` (filter and knowledge come from it).
        hidden: width of the Q-head.
    """

    def __init__(self, fetch_map, hidden: int = 64):
        super().__init__()
        revision = JeffreyNormalization(beta=0.3, r=1.0, threshold=0.1, temperature=0.05, learnable=True)
        model = fetch_map.model()
        self.update = BeliefUpdate(FactoredFilter.from_model(model), revision, bias=Knowledge.from_model(model))
        n_in = self.update.prior().numel() + 4 + 1
        self.q = nn.Sequential(nn.Linear(n_in, hidden), nn.ReLU(), nn.Linear(hidden, 4))

    def forward(self, obs, action, heading, holding, first):
        """``obs`` ``(B, T, 3)``; ``action``, ``heading``, ``holding``, ``first`` ``(B, T)``, the
        action at ``t`` taken after the observation at ``t``."""
        # The belief at t is predicted with the action and the context (heading * 2 + holding,
        # the fully observed part of the state) of t - 1.
        before = lambda x: torch.cat([x[:, :1], x[:, :-1]], 1)  # noqa: E731
        context = heading * 2 + holding.long()
        belief = self.update.scan(obs, before(action), before(context), first)
        features = torch.cat([
            belief.flatten(2), nn.functional.one_hot(heading, 4).float(), holding[..., None].float(),
        ], -1)
        return self.q(features)


def main(envs: int = 32, steps: int = 40, iters: int = 30, seed: int = 0) -> dict:
    """Record ``envs`` x ``steps`` expert steps, train for ``iters`` updates; return β, r and the
    loss before and after."""
    torch.manual_seed(seed)
    env_cfg = OmegaConf.to_container(OmegaConf.load(CONF_DIR / "env" / "fetch.yaml"), resolve=True)
    env = FetchEnv(**env_cfg, batch_size=[envs], seed=seed, return_state=True)
    shortest = ShortestPathPolicy(env.map)
    data = collect(env, BehaviourPolicy(shortest, 0.2, 4, torch.Generator().manual_seed(seed)), steps)
    target = shortest.table[  # the expert's own action, without the noise
        data["state"][..., 0], data["state"][..., 1], data["heading"], data["holding"].long()]
    net = RevisingQNet(env.map)
    opt = torch.optim.Adam(net.parameters(), lr=1e-2)
    inputs = [data[k] for k in ("obs", "action", "heading", "holding", "first")]
    revision = net.update.revision
    before = {"beta": revision.beta.item(), "r": revision.r.item()}
    losses = []
    for _ in range(iters):
        q = net(*inputs)
        loss = nn.functional.cross_entropy(q.reshape(-1, 4), target.reshape(-1))
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    after = {"beta": revision.beta.item(), "r": revision.r.item()}
    return {"before": before, "after": after, "first_loss": losses[0], "last_loss": losses[-1]}


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--envs", type=int, default=32)
    p.add_argument("--steps", type=int, default=40)
    p.add_argument("--iters", type=int, default=30)
    args = p.parse_args()
    torch.set_num_threads(1)  # many small ops: one thread is fastest
    out = main(args.envs, args.steps, args.iters)
    print(f"loss {out['first_loss']:.3f} -> {out['last_loss']:.3f}; "
          f"beta {out['before']['beta']:.3f} -> {out['after']['beta']:.3f}, "
          f"r {out['before']['r']:.3f} -> {out['after']['r']:.3f}")

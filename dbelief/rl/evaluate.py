"""Greedy evaluation over a fixed number of episodes, each counted once (SPEC §7)."""

from __future__ import annotations

import math

import torch
from torchrl.envs import EnvBase

__all__ = ["evaluate", "summarize"]


def summarize(returns: torch.Tensor, success: torch.Tensor) -> dict[str, float]:
    """Mean return, its standard error and the success rate of a set of episodes."""
    n = returns.numel()
    r = returns.double()
    sem = float(r.std(unbiased=True) / math.sqrt(n)) if n > 1 else 0.0
    return {
        "episodes": n,
        "mean_return": float(r.mean()) if n else float("nan"),
        "return_sem": sem,
        "success_rate": float(success.double().mean()) if n else float("nan"),
    }


@torch.no_grad()
def evaluate(env: EnvBase, learner, episodes: int) -> dict[str, float]:
    """Run ``episodes`` greedy episodes on the batched ``env`` (its envs start from the hall).

    Episode ``k`` runs in env ``k mod B``: env ``j`` has a quota of its first
    ``ceil((episodes - j) / B)`` episodes and later ones are not counted. Which episodes count is
    fixed before any is run, so short episodes (crashes) are not favoured the way they would be
    by counting whichever finish first.
    """
    if episodes < 1:
        raise ValueError(f"eval.episodes must be >= 1, got {episodes}")
    B = env.batch_size[0]
    device = env.device
    quota = (episodes - torch.arange(B, device=device) + B - 1).clamp_min(0) // B
    count = torch.zeros(B, dtype=torch.long, device=device)
    ep_return = torch.zeros(B, device=device)
    returns, successes = [], []
    td = env.reset()
    while bool((count < quota).any()):
        td.set("action", learner.act(td, explore=False))
        stepped, td = env.step_and_maybe_reset(td)
        nxt = stepped.get("next")
        ep_return += nxt.get("reward").reshape(B)
        done = nxt.get("done").reshape(B)
        record = done & (count < quota)
        returns.append(ep_return[record])
        successes.append(nxt.get("success").reshape(B)[record])
        count += done.long()
        ep_return = torch.where(done, torch.zeros_like(ep_return), ep_return)
    return summarize(torch.cat(returns).cpu(), torch.cat(successes).cpu())

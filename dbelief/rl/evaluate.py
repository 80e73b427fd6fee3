"""Greedy evaluation over a fixed number of episodes, each counted once (model §7)."""

from __future__ import annotations

import math

import torch
from torchrl.envs import EnvBase, RewardSum, TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type

from dbelief.rl.rollout import RETURN_KEY, Rollout, episode_ends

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
def evaluate(env: EnvBase, policy, episodes: int) -> dict[str, float]:
    """Run ``episodes`` episodes of ``policy`` (a learner's :attr:`policy`) on the batched
    ``env`` (its envs start from the hall), with exploration off
    (``ExplorationType.DETERMINISTIC``: the greedy policy). An episode's return is the env's
    ``("next", "episode_reward")`` where it ends: TorchRL's ``RewardSum``, which every
    :func:`~dbelief.rl.builders.make_env` env has and which is appended to any other env (a
    bare domain env, say) for the evaluation.

    Episode ``k`` runs in env ``k mod B``: env ``j`` has a quota of its first
    ``ceil((episodes - j) / B)`` episodes and later ones are not counted. Which episodes count is
    fixed before any is run, so short episodes (crashes) are not favoured the way they would be
    by counting whichever finish first.

    Besides :func:`summarize`'s figures, how the counted episodes ended (model §1): ``crash_rate``
    (terminated without success: a collision, with ``collision_ends_episode``), ``timeout_rate``
    (truncated at the step limit) and ``mean_length`` (steps per episode). Where the base env
    has a ``discount`` below 1 (RockSample's 0.95, docs/model.md "RockSample"), also
    ``mean_discounted_return`` ``Σ_t γ^t r_t`` and its standard error ``discounted_return_sem``
    (the published metric there).
    """
    if episodes < 1:
        raise ValueError(f"eval.episodes must be >= 1, got {episodes}")
    B = env.batch_size[0]
    device = env.device
    quota = (episodes - torch.arange(B, device=device) + B - 1).clamp_min(0) // B
    count = torch.zeros(B, dtype=torch.long, device=device)
    length = torch.zeros(B, dtype=torch.long, device=device)
    discount = float(getattr(getattr(env, "base_env", env), "discount", 1.0))
    if RETURN_KEY not in env.full_observation_spec.keys():
        env = TransformedEnv(env, RewardSum(), auto_unwrap=False)
    discounted = torch.zeros(B, dtype=torch.float64, device=device)
    returns, successes, crashes, timeouts, lengths, disc = [], [], [], [], [], []
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        rollout = Rollout(env, policy)
        while bool((count < quota).any()):
            transition = rollout.step()
            done, ret, success = episode_ends(transition)
            if discount < 1.0:
                reward = transition.get(("next", "reward")).reshape(B).double()
                discounted = discounted + discount ** length.double() * reward
                disc.append(discounted[done & (count < quota)])
                discounted = discounted.masked_fill(done, 0.0)
            length += 1
            record = done & (count < quota)
            returns.append(ret[record])
            successes.append(success[record])
            terminated = transition.get(("next", "terminated")).reshape(B)
            crashes.append((terminated & ~success)[record])
            timeouts.append(~terminated[record])   # done and not terminated: truncated
            lengths.append(length[record])
            length = length.masked_fill(done, 0)
            count += done.long()
    out = summarize(torch.cat(returns).cpu(), torch.cat(successes).cpu())
    for key, parts in (("crash_rate", crashes), ("timeout_rate", timeouts), ("mean_length", lengths)):
        out[key] = float(torch.cat(parts).double().mean()) if out["episodes"] else float("nan")
    if discount < 1.0:
        d = summarize(torch.cat(disc).cpu(), torch.zeros(0))
        out["mean_discounted_return"], out["discounted_return_sem"] = d["mean_return"], d["return_sem"]
    return out

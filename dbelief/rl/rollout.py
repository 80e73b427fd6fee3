"""The one rollout path: a policy module writes ``"action"``, the batched env steps, and the
episodes that finished are reset in place (TorchRL's ``step_and_maybe_reset``).

Training (:mod:`dbelief.runtime.loop`), greedy evaluation (:mod:`dbelief.rl.evaluate`), the fit's
recording (:func:`dbelief.rl.trajectories.collect`) and the bench all step through
:class:`Rollout`; a learner's ``policy`` is the same module that ``env.rollout(policy=...)`` and
TorchRL's collectors take. Whether the policy explores follows TorchRL's exploration type:
``set_exploration_type(ExplorationType.DETERMINISTIC)`` turns every exploration module off.

Examples:
    >>> from omegaconf import OmegaConf
    >>> from dbelief.domains.fetch import FetchEnv
    >>> env = FetchEnv(**OmegaConf.load("conf/env/fetch.yaml"), batch_size=[3], seed=0)
    >>> rollout = Rollout(env, RandomPolicy(4, torch.Generator().manual_seed(0)))
    >>> transition = rollout.step()
    >>> transition["action"].shape, transition["next", "reward"].shape
    (torch.Size([3]), torch.Size([3, 1]))
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.envs import EnvBase

__all__ = ["Rollout", "RandomPolicy", "RETURN_KEY", "episode_ends"]


class Rollout:
    """Steps ``env`` under ``policy``; :attr:`td` is the current root tensordict (observations
    and, in a transformed env, beliefs) that the next step acts on.

    Args:
        env: a batched env (``batch_size == [B]``).
        policy: a ``TensorDictModule`` (or any callable on a tensordict) that writes
            ``"action"`` ``(B,)`` into the tensordict it is given and returns it.
        td: the tensordict to continue from (a resumed run's); ``None`` resets ``env``.
    """

    def __init__(self, env: EnvBase, policy, td: TensorDictBase | None = None):
        self.env, self.policy = env, policy
        self.td = env.reset() if td is None else td

    def step(self) -> TensorDictBase:
        """One batched step. Returns the transition: the observation at ``t`` with the action
        (and whatever else the policy wrote) at its root and the step's outcome under
        ``"next"``; :attr:`td` becomes the root of ``t + 1`` (reset observations for the envs
        that were done)."""
        # No graph: actions need none, the outputs are kept for a step (and stored), and a
        # belief with trainable parameters (learner.train_belief) is recomputed where its
        # gradient is wanted (dbelief.rl.belief_windows), not built up here step after step.
        with torch.no_grad():
            td = self.policy(self.td)
            transition, self.td = self.env.step_and_maybe_reset(td)
        return transition


#: Where TorchRL's ``RewardSum`` (on every :func:`~dbelief.rl.builders.make_env` env) keeps each
#: env's return so far, ``(B, 1)``: at the root, the running episode's; under ``"next"`` of a
#: transition, including that step's reward.
RETURN_KEY = "episode_reward"


def episode_ends(transition: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``(done, returns, success)`` of a :class:`Rollout` transition, each ``(B,)``: which
    episodes ended at this step, every env's return including this step (``("next",
    "episode_reward")``, TorchRL's ``RewardSum``; index it where ``done``) and whether the
    ended ones succeeded.

    Raises:
        ValueError: where the env counts no returns (it was not built by ``make_env``: append
            ``torchrl.envs.RewardSum()`` to it).
    """
    nxt = transition.get("next")
    returns = nxt.get(RETURN_KEY, None)
    if returns is None:
        raise ValueError(f"the env writes no {RETURN_KEY!r}: build it with dbelief.rl.builders.make_env, "
                         "or append torchrl.envs.RewardSum() to it")
    B = returns.shape[0]
    return nxt.get("done").reshape(B), returns.reshape(B), nxt.get("success").reshape(B)


class RandomPolicy(TensorDictModuleBase):
    """Uniformly random actions from its own generator (the bench's load, a smoke test).

    Args:
        n_actions: size of the action space.
        generator: the source of the draws (on the env's device).
    """

    in_keys: list = []
    out_keys = ["action"]

    def __init__(self, n_actions: int, generator: torch.Generator):
        super().__init__()
        self.n_actions, self.rng = int(n_actions), generator

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        a = torch.randint(self.n_actions, tensordict.batch_size, generator=self.rng,
                          device=self.rng.device)
        return tensordict.set("action", a)

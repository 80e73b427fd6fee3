"""The interface every learner offers to the one training loop (``dbelief.train``)."""

from __future__ import annotations

import abc

import torch
from tensordict import TensorDictBase

__all__ = ["Learner", "EpsilonSchedule", "greedy"]


def greedy(q: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
    """Argmax over the last dim with ties broken uniformly at random (unseen states have all-zero
    Q-values, so a fixed tie rule would always pick action 0)."""
    noise = torch.rand(q.shape, generator=generator, device=q.device)
    best = q == q.max(-1, keepdim=True).values
    return torch.where(best, noise, torch.full_like(noise, -1.0)).argmax(-1)


class EpsilonSchedule:
    """Linear ε from ``start`` to ``end`` over the first ``fraction`` of the training episodes,
    then constant (SPEC §7: the paper gives none)."""

    def __init__(self, start: float, end: float, fraction: float, total_episodes: int):
        for name, v in (("epsilon_start", start), ("epsilon_end", end)):
            if not 0.0 <= float(v) <= 1.0:
                raise ValueError(f"{name} must be in [0, 1], got {v!r}")
        if not 0.0 <= float(fraction) <= 1.0:
            raise ValueError(f"epsilon_fraction must be in [0, 1], got {fraction!r}")
        self.start, self.end = float(start), float(end)
        self.horizon = max(1.0, float(fraction) * total_episodes)

    def __call__(self, episodes: int) -> float:
        frac = min(1.0, episodes / self.horizon)
        return self.start + frac * (self.end - self.start)


class Learner(abc.ABC):
    """What the training loop needs of a learner.

    The loop calls :meth:`act` on the transformed env's tensordict, steps the envs, then
    :meth:`update` on the transition (the stepped tensordict with its ``"next"`` entry), and
    :meth:`set_progress` with the number of completed training episodes so that schedules
    (α, ε) advance by episode.
    """

    name: str = "learner"
    #: Learning updates done so far (gradient steps, or batched table updates); the loop
    #: reports their rate next to the env steps' (issue 4, throughput).
    updates: int = 0

    @abc.abstractmethod
    def act(self, td: TensorDictBase, explore: bool) -> torch.Tensor:
        """Actions ``(B,)`` int64 for the observations in ``td``."""

    def update(self, transition: TensorDictBase) -> None:  # noqa: B027 -- planners don't learn
        """Learn from one batched transition."""

    def set_progress(self, episodes: int) -> None:  # noqa: B027
        """Advance schedules to ``episodes`` completed training episodes."""

    def metrics(self) -> dict[str, float]:
        """Scalars for the metrics CSV (α, ε, table size, ...)."""
        return {}

    @abc.abstractmethod
    def state_dict(self) -> dict:
        """Everything needed to continue training exactly: whatever changes while training
        (a Q-table and its key index; or networks, target network, optimizer state and replay
        buffer), the learner's generators and counters. The training loop stores it in the
        run's checkpoint (issue 7), which is read with ``torch.load(weights_only=True)``: use
        tensors, numbers, strings, ``None`` and lists/tuples/dicts of them only (for example
        ``TensorDict.to_dict()`` rather than a TensorDict)."""

    @abc.abstractmethod
    def load_state_dict(self, state: dict) -> None:
        """Restore what :meth:`state_dict` returned."""

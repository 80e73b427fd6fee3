"""The interface every learner offers to the one training loop (:mod:`dbelief.runtime.loop`), and
the exploration parts the learners share."""

from __future__ import annotations

import abc
from collections.abc import Callable

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.envs.utils import ExplorationType, exploration_type

__all__ = ["Learner", "EpsilonSchedule", "EpsilonGreedy", "greedy", "exploring"]


def exploring() -> bool:
    """Whether exploration modules act now: TorchRL's rule (``EGreedyModule``'s), on under
    ``ExplorationType.RANDOM`` and where no type is set, off under ``DETERMINISTIC`` etc."""
    return exploration_type() in (ExplorationType.RANDOM, None)


def greedy(q: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
    """Argmax over the last dim with ties broken uniformly at random (unseen states have all-zero
    Q-values, so a fixed tie rule would always pick action 0)."""
    noise = torch.rand(q.shape, generator=generator, device=q.device)
    # amax: the values of max without its indices (a third of its time on (B, 4) here)
    return noise.masked_fill_(q != q.amax(-1, keepdim=True), -1.0).argmax(-1)


class EpsilonSchedule:
    """Linear ε from ``start`` to ``end`` over the first ``fraction`` of the training episodes,
    then constant (model §7: the paper gives none)."""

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


class EpsilonGreedy(TensorDictModuleBase):
    """ε-greedy exploration as a policy's last module: with probability ``epsilon()`` the
    ``"action"`` ``(B,)`` becomes a uniformly random one, drawn from ``generator`` (first the
    random actions, then the coins). Acts only while :func:`exploring`.

    TorchRL's ``EGreedyModule`` does the same from the global generator; this one keeps every
    draw of a learner on the learner's own generator, so a run is determined by its seed
    whatever else draws from the global one.

    Args:
        n_actions: size of the action space.
        epsilon: called at each step for the current ε (a schedule of training progress).
        generator: the source of the draws.
    """

    in_keys = ["action"]
    out_keys = ["action"]

    def __init__(self, n_actions: int, epsilon: Callable[[], float], generator: torch.Generator):
        super().__init__()
        self.n_actions, self.epsilon, self.rng = int(n_actions), epsilon, generator

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if not exploring():
            return tensordict
        action = tensordict.get("action")
        B, dev = action.shape[0], action.device
        rand = torch.randint(self.n_actions, (B,), generator=self.rng, device=dev)
        coin = torch.rand(B, generator=self.rng, device=dev) < self.epsilon()
        return tensordict.set("action", torch.where(coin, rand, action))


class Learner(abc.ABC):
    """What the training loop needs of a learner.

    The loop runs :attr:`policy` on the transformed env's tensordict (it writes
    ``"action"``), steps the envs, then calls :meth:`update` on the transition (the stepped
    tensordict with its ``"next"`` entry) and :meth:`set_progress` with the number of
    completed training episodes, so that schedules (α, ε) advance by episode. Evaluation runs
    the same policy under ``set_exploration_type(ExplorationType.DETERMINISTIC)``, which turns
    its exploration modules off.
    """

    name: str = "learner"
    #: Whether some training episodes are played by a demonstrator rather than the learner's
    #: own policy. Such a learner marks each transition in :meth:`update` with
    #: ``transition["demo"]`` ``(B,)`` bool (the envs whose episode is a demonstration), and
    #: the training loop reports those episodes apart from the learner's own (metrics.csv's
    #: ``demo_*`` columns; ``mean_return`` and ``success_rate`` are then the learner's own).
    demonstrates: bool = False
    #: Learning updates done so far (gradient steps, or batched table updates); the loop
    #: reports their rate next to the env steps'.
    updates: int = 0

    @property
    @abc.abstractmethod
    def policy(self) -> TensorDictModuleBase:
        """The acting module (actor, then exploration): reads the belief keys and the
        context (``"context"``, or the model's context attributes by their names) and writes
        ``"action"`` ``(B,)`` int64, so ``env.rollout(policy=...)`` and TorchRL's collectors
        take it as it is."""

    #: Whether the learner can read the raw observations (``filter=none``, model §7c) instead
    #: of a belief; :func:`~dbelief.rl.builders.make_env` refuses ``filter=none`` otherwise.
    reads_observations: bool = False

    def env_transforms(self) -> list:
        """Transforms the learner needs on every env it acts on (training and evaluation),
        new instances at each call: :func:`~dbelief.rl.builders.make_learner` appends them to
        the env it is given, :func:`~dbelief.rl.builders.add_env_transforms` to another. A
        recurrent learner's ``InitTracker`` and hidden-state primer; none by default."""
        return []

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
        run's checkpoint, which is read with ``torch.load(weights_only=True)``: use
        tensors, numbers, strings, ``None`` and lists/tuples/dicts of them only (for example
        ``TensorDict.to_dict()`` rather than a TensorDict)."""

    @abc.abstractmethod
    def load_state_dict(self, state: dict) -> None:
        """Restore what :meth:`state_dict` returned."""

"""The interface every learner offers to the one training loop (:mod:`dbelief.runtime.loop`), and
the exploration parts the learners share: ε schedules and the one ε-greedy module
(:class:`SeededEGreedy`, TorchRL's ``EGreedyModule`` on a learner's own generator)."""

from __future__ import annotations

import abc
import math
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.envs.utils import ExplorationType, exploration_type
from torchrl.modules import EGreedyModule

__all__ = ["ReplayLearner", "check_positive", "demo_rows", "Learner", "EpsilonSchedule", "SeededEGreedy", "greedy", "exploring"]


def exploring() -> bool:
    """Whether exploration modules act now: TorchRL's rule (``EGreedyModule``'s), on under
    ``ExplorationType.RANDOM`` and where no type is set, off under ``DETERMINISTIC`` etc."""
    return exploration_type() in (ExplorationType.RANDOM, None)


def tied_best(q: torch.Tensor) -> torch.Tensor:
    """``(..., A)`` bool: the actions at the maximum of ``q`` over its last dim (all the tied
    ones). ``amax``: the values of ``max`` without its indices (a third of its time on (B, 4))."""
    return q == q.amax(-1, keepdim=True)


def greedy(q: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
    """Argmax over the last dim with ties broken uniformly at random (unseen states have all-zero
    Q-values, so a fixed tie rule would always pick action 0)."""
    noise = torch.rand(q.shape, generator=generator, device=q.device)
    return noise.masked_fill_(~tied_best(q), -1.0).argmax(-1)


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


class SeededEGreedy(EGreedyModule):
    """TorchRL's ``EGreedyModule`` with every random draw taken from ``generator``: the one
    ε-greedy of the project (the tabular learner's policy, the fit's behaviour policy, DQN's).

    With probability ε the ``action_key`` entry (``(B,)`` for a batch of ``B`` envs, or any
    batch shape) becomes a uniformly random sample of ``spec``; TorchRL's own ``forward`` does
    that (first the coins, ``(B,)``, then the random actions), and only while exploring
    (:func:`exploring`: off under ``ExplorationType.DETERMINISTIC``, the evaluation).

    TorchRL's module draws from the global generator; this one runs that forward inside
    ``torch.random.fork_rng`` with the global state set from ``generator`` and writes the
    advanced state back into ``generator``, so its draws follow ``generator`` alone (the
    project's one generator per part: a run is determined by its seed whatever else draws from
    the global generator) and the global generator is left as it was.

    ε is the ``eps`` buffer (float32): it starts at ``eps_init``; :meth:`step` anneals it
    linearly to ``eps_end`` over ``annealing_num_steps`` calls (TorchRL's schedule, per call);
    :meth:`set_eps` sets it directly (the tabular learner's schedule, linear over training
    episodes, :class:`EpsilonSchedule`). ``eps_end=None`` is a constant ε.

    Args:
        spec: the action spec the random actions are drawn from (e.g. ``Categorical(4)``).
        eps_init, eps_end, annealing_num_steps: ε and its schedule, as in ``EGreedyModule``;
            both values in ``[0, 1]``.
        generator: the source of the draws; the module runs on its device.
        action_key: where the action is.
    """

    def __init__(self, spec, eps_init: float = 1.0, eps_end: float | None = None,
                 annealing_num_steps: int = 1000, *, generator: torch.Generator,
                 action_key="action"):
        eps_end = eps_init if eps_end is None else eps_end
        for name, v in (("eps_init", eps_init), ("eps_end", eps_end)):
            if not 0.0 <= float(v) <= 1.0:
                raise ValueError(f"{name} must be in [0, 1], got {v!r}")
        if not isinstance(generator, torch.Generator):
            raise TypeError(f"generator must be a torch.Generator, got {type(generator).__name__}")
        super().__init__(spec, float(eps_init), float(eps_end), int(annealing_num_steps),
                         action_key=action_key, device=generator.device)
        self.generator = generator

    def set_eps(self, eps: float) -> None:
        """Set ε (the ``eps`` buffer) to ``eps`` in ``[0, 1]``."""
        if not 0.0 <= float(eps) <= 1.0:
            raise ValueError(f"epsilon must be in [0, 1], got {eps!r}")
        self.eps.fill_(float(eps))

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        device = self.generator.device
        cpu = device.type == "cpu"
        # fork_rng always forks the CPU generator; an accelerator's only where asked for.
        devices = [] if cpu else [device.index if device.index is not None
                                  else torch.get_device_module(device.type).current_device()]
        with torch.random.fork_rng(devices=devices, device_type="cuda" if cpu else device.type):
            if cpu:
                torch.set_rng_state(self.generator.get_state())
            else:
                torch.get_device_module(device.type).set_rng_state(self.generator.get_state(), devices[0])
            out = super().forward(tensordict)
            self.generator.set_state(torch.get_rng_state() if cpu else
                                     torch.get_device_module(device.type).get_rng_state(devices[0]))
        return out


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

    def policy_state(self) -> dict:
        """A copy (not shared with the live learner) of what the greedy policy reads, for
        ``train.select`` (:class:`~dbelief.runtime.selection.PolicySelector`) to keep the best
        one: a table, or a network's parameters, without what only training reads (a replay
        buffer, an optimizer, schedules, counters)."""
        raise NotImplementedError(f"learner={self.name} cannot keep a copy of its policy, so "
                                  "train.select does not work with it")

    def load_policy_state(self, state: dict) -> None:
        """Act with the policy of a :meth:`policy_state` copy; the rest of the learner (its
        generators, schedules and counters) stays as it is."""
        raise NotImplementedError(f"learner={self.name} cannot load a copy of its policy")

    def generators(self) -> list[torch.Generator]:
        """The learner's own generators (its ``rng`` and its demonstrator's), which
        ``train.select``'s validations put back as they found them: a greedy policy may still
        draw from one (the tabular learner breaks ties at random)."""
        found = [getattr(self, "rng", None), getattr(getattr(self, "planner", None), "rng", None)]
        return [g for g in found if isinstance(g, torch.Generator)]


def check_positive(name: str, value, integer: bool = False) -> None:
    """A ``ValueError`` naming ``learner.<name>`` unless ``value`` is a finite number > 0
    (``integer``: an integer >= 1; a bool is neither)."""
    ok = isinstance(value, int) if integer else isinstance(value, (int, float))
    if not ok or isinstance(value, bool) or not value > 0 or not math.isfinite(value):
        kind = "an integer >= 1" if integer else "a number > 0"
        raise ValueError(f"learner.{name} must be {kind}, got {value!r}")


def demo_rows(n_demo: int, n_agent: int, ratio: float, batch: int) -> int:
    """How many of a batch of ``batch`` come from the demonstrations (DQfD, Hester et al.
    2018: they are kept, a share of every batch): their share of what is stored, but at least
    ``ratio`` while there are any, and all of it while the agent's buffer is empty; at least
    one. ``n_demo``, ``n_agent``: the transitions (or steps) each buffer holds."""
    if n_demo == 0:
        return 0
    share = max(ratio, n_demo / (n_demo + n_agent)) if n_agent else 1.0
    return min(batch, max(1, round(share * batch)))


class ReplayLearner(Learner):
    """What DQN and DRQN share around their replay buffers: the demonstrations kept in a
    buffer of their own (DQfD), and one gradient step per ``transitions_per_update`` stored
    transitions once ``learning_starts`` are held.

    A subclass sets ``buffer``, ``demo_buffer`` (``None`` without demonstrations), ``mixer``
    (the :class:`~dbelief.rl.learners.dqn.DemonstrationMixer` or ``None``), ``device``,
    ``learning_starts``, ``transitions_per_update`` and ``_owed = 0``, and defines
    ``_sample()`` and ``_gradient_step(batch)``.
    """

    @property
    def demo_started(self) -> int:
        """Demonstration episodes handed out so far."""
        return self.mixer.started if self.mixer is not None else 0

    @property
    def stored(self) -> int:
        """Transitions held, the agent's and the demonstrations'."""
        return len(self.buffer) + (len(self.demo_buffer) if self.demo_buffer is not None else 0)

    def _demo_mask(self, B: int) -> torch.Tensor:
        """``(B,)`` bool: the envs whose current step is a demonstration's."""
        return (self.mixer.current(B) if self.mixer is not None
                else torch.zeros(B, dtype=torch.bool, device=self.device))

    def _store(self, data: TensorDictBase, demo: torch.Tensor) -> None:
        """Extend the buffers with ``data`` ``(B,)``: the demonstrated rows (``demo``) into
        the demonstrations' buffer, the others into the agent's."""
        if self.demo_buffer is not None and bool(demo.any()):
            self.demo_buffer.extend(data[demo])
            data = data[~demo]
        if data.batch_size[0]:
            self.buffer.extend(data)

    def policy_state(self) -> dict:
        """The online value network's parameters and, with ``learner.train_belief``, the
        trained belief's (a copy): what the greedy policy reads, without the replay buffers."""
        params = self.loss.value_network_params
        return {"value_network": {".".join(k): v.detach().clone() for k, v in params.items(True, True)},
                "belief": None if self.belief is None else
                {k: v.detach().clone() for k, v in self.belief.update.state_dict().items()}}

    def load_policy_state(self, state: dict) -> None:
        own = {".".join(k): v for k, v in self.loss.value_network_params.items(True, True)}
        saved = state["value_network"]
        if own.keys() != saved.keys() or any(own[k].shape != saved[k].shape for k in own):
            raise ValueError("the kept policy's value network does not fit this learner's")
        with torch.no_grad():  # in place: the actor and the loss module share these tensors
            for k, v in own.items():
                v.copy_(saved[k])
        if self.belief is not None:
            self.belief.update.load_state_dict(state["belief"])

    def _learn(self, B: int) -> None:
        """The gradient steps that ``B`` newly stored transitions are owed."""
        if self.stored < self.learning_starts:
            return
        self._owed += B
        n, self._owed = divmod(self._owed, self.transitions_per_update)
        for _ in range(n):
            self._gradient_step(self._sample())

"""RockSample(n, k) as a batched TorchRL environment (docs/model.md, "RockSample")."""

from __future__ import annotations

import functools
from collections.abc import Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Categorical, Composite
from torchrl.envs import EnvBase

from dbelief.core.model import FactoredPOMDP
from dbelief.domains.model_env import as_batch_size, step_specs
from dbelief.domains.rocksample.rules import BAD, GOOD, NONE, RockSample, rocksample

__all__ = ["RockSampleEnv"]


@functools.lru_cache(maxsize=2)
def _model(rules_key: tuple) -> FactoredPOMDP:
    """The model of the rules with this key, built once per process: training and evaluation
    envs of one run share it (RS(15,15)'s takes about a minute and 5 GB to build)."""
    n, rocks, start, correlation, groups, d0, discount = rules_key
    return RockSample(n, rocks, start, correlation=correlation, groups=groups, d0=d0,
                      discount=discount).model()


class RockSampleEnv(EnvBase):
    """RockSample(n, k), all ``B`` envs stepped by batched torch ops: the fast sampler of the
    rules' tables (:class:`~dbelief.domains.rocksample.rules.RockSample`), which index by
    action and cell, so a step costs ``O(B k)`` whatever ``2^k``.

    Keys, as for every model's env (:class:`~dbelief.domains.model_env.ModelEnv`):
    ``obs_r<i>`` (0 none, 1 good, 2 bad) for each rock; ``context`` (the cell ``x * n + y``),
    ``x``, ``y``; ``success`` (always false: RockSample is judged by its return); with
    ``return_state=True`` also ``("state", "r<i>")`` (0 bad, 1 good). Action: ``0 .. 4 + k``
    (North, East, South, West, Sample, Check_0 ..). :attr:`discount` is the reported return's
    (:func:`~dbelief.rl.evaluate.evaluate` reads it); :attr:`model`, built on first use, is
    the instance's :class:`~dbelief.core.model.FactoredPOMDP`.

    Args:
        instance: ``"7_8"``, ``"11_11"`` (published layouts) or ``"<n>_<k>"`` (rocks drawn from
            ``map_seed``); or ``None`` and ``n``, ``k`` (and optionally ``rocks``, ``start_cell``: the start, named apart from
            the fetch task's ``start`` option, which evaluation sets).
        correlation, groups, d0, discount: see :class:`~dbelief.domains.rocksample.rules.RockSample`.
        max_steps: truncation length (>= 1; 200 as published).
        return_state: also write the true rock values under ``"state"``.
        batch_size: ``B``, ``[B]`` or ``torch.Size([B])``.
        device: torch device of all tensors.
        seed: seed of the env's own ``torch.Generator``.

    Examples:
        >>> env = RockSampleEnv("7_8", batch_size=3, seed=0)
        >>> td = env.reset()
        >>> td["x"].tolist(), td["y"].tolist(), td["obs_r0"].tolist()  # start (0, 3), no reading yet
        ([0, 0, 0], [3, 3, 3], [0, 0, 0])
        >>> td["action"] = torch.tensor([3, 1, 4])                    # West off the grid, East, Sample
        >>> env.step(td)["next", "reward"].squeeze(-1).tolist()
        [-100.0, 0.0, -100.0]
    """

    def __init__(self, instance: str | None = "7_8", n: int | None = None, k: int | None = None,
                 rocks: Sequence[Sequence[int]] | None = None, start_cell: Sequence[int] | None = None,
                 map_seed: int = 0, correlation: float = 0.5, groups=None, d0: float = 20.0,
                 discount: float = 0.95, max_steps: int = 200, return_state: bool = False,
                 batch_size=(1,), device=None, seed: int | None = None):
        self.rules = rs = rocksample(instance, n=n, k=k, map_seed=map_seed, rocks=rocks, start=start_cell,
                                     correlation=correlation, groups=groups, d0=d0, discount=discount)
        if isinstance(max_steps, bool) or not isinstance(max_steps, int) or max_steps < 1:
            raise ValueError(f"env.max_steps must be an integer >= 1, got {max_steps!r}")
        super().__init__(batch_size=as_batch_size(batch_size), device=device)
        self.max_steps, self.return_state, self.discount = max_steps, bool(return_state), rs.discount
        dev = self.device
        self.rng = torch.Generator(device=dev)
        self.rng.manual_seed(torch.seed() if seed is None else int(seed))
        self._next_cell = rs.next_cell.to(dev)
        self._base_reward = rs.base_reward.float().to(dev)
        self._exits = rs.exits.to(dev)
        self._sampled = rs.sampled.to(dev)
        self._checked = rs.checked.to(dev)
        self._accuracy = rs.accuracy.float().t().contiguous().to(dev)          # (C, k)
        group = torch.empty(rs.k, dtype=torch.long)
        for gi, g in enumerate(rs.groups):
            group[list(g)] = gi
        self._group = group.to(dev)
        self._model: FactoredPOMDP | None = None
        B = self.batch_size[0]
        self._cell = torch.full((B,), rs.cell(*rs.start), dtype=torch.long, device=dev)
        self._rocks = torch.zeros(B, rs.k, dtype=torch.long, device=dev)
        self._t = torch.zeros(B, dtype=torch.long, device=dev)
        self._obs = torch.zeros(B, rs.k, dtype=torch.long, device=dev)
        self._make_specs()

    @property
    def model(self) -> FactoredPOMDP:
        """The instance's :class:`~dbelief.core.model.FactoredPOMDP` (built once, on first use;
        :meth:`~dbelief.domains.rocksample.rules.RockSample.model`)."""
        if self._model is None:
            rs = self.rules
            self._model = _model((rs.n, rs.rocks, rs.start, rs.correlation, rs.groups, rs.d0, rs.discount))
        return self._model

    def _make_specs(self):
        B, rs = self.batch_size, self.rules
        obs = {f"obs_{a}": Categorical(3, shape=B, dtype=torch.long) for a in rs.attributes}
        obs["context"] = Categorical(rs.n_cells, shape=B, dtype=torch.long)
        obs["x"] = Categorical(rs.n, shape=B, dtype=torch.long)
        obs["y"] = Categorical(rs.n, shape=B, dtype=torch.long)
        obs["success"] = Categorical(2, shape=(*B, 1), dtype=torch.bool)
        if self.return_state:
            obs["state"] = Composite({a: Categorical(2, shape=B, dtype=torch.long) for a in rs.attributes},
                                     shape=B)
        self.observation_spec = Composite(obs, shape=B)
        self.action_spec, self.reward_spec, self.full_done_spec = step_specs(B, rs.n_actions)

    def _set_seed(self, seed: int | None):
        self.rng.manual_seed(int(seed) if seed is not None else torch.seed())

    def _draw_rocks(self, B: int) -> torch.Tensor:
        """``(B, k)`` rock values from the prior: each group's ``z`` with probability 1/2, then
        each rock good with probability ``c`` if ``z = 1`` and ``1 - c`` otherwise."""
        rs = self.rules
        z = torch.rand(B, len(rs.groups), generator=self.rng, device=self.device) < 0.5
        p_good = torch.where(z[:, self._group], rs.correlation, 1.0 - rs.correlation)
        u = torch.rand(B, rs.k, generator=self.rng, device=self.device)
        return (u < p_good).long()

    def _td(self, obs, success, done) -> TensorDict:
        n = self.rules.n
        data = {f"obs_{a}": obs[:, i] for i, a in enumerate(self.rules.attributes)}
        data.update(context=self._cell, x=self._cell // n, y=self._cell % n, success=success, **done)
        if self.return_state:
            data["state"] = TensorDict({a: self._rocks[:, i] for i, a in enumerate(self.rules.attributes)},
                                       batch_size=self.batch_size)
        return TensorDict(data, batch_size=self.batch_size, device=self.device)

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        B, rs = self.batch_size[0], self.rules
        rocks = self._draw_rocks(B)
        cell = torch.full((B,), rs.cell(*rs.start), dtype=torch.long, device=self.device)
        obs = torch.full((B, rs.k), NONE, dtype=torch.long, device=self.device)
        mask = None
        if tensordict is not None and "_reset" in tensordict.keys():
            mask = tensordict.get("_reset").reshape(B)
        if mask is None:
            self._rocks, self._cell, self._obs = rocks, cell, obs
            self._t = torch.zeros_like(self._t)
        else:
            self._rocks = torch.where(mask.unsqueeze(-1), rocks, self._rocks)
            self._cell = torch.where(mask, cell, self._cell)
            self._obs = torch.where(mask.unsqueeze(-1), obs, self._obs)
            self._t = self._t.masked_fill(mask, 0)
        falses = torch.zeros(B, 1, dtype=torch.bool, device=self.device)
        done = {"done": falses, "terminated": falses.clone(), "truncated": falses.clone()}
        return self._td(self._obs.clone(), falses.clone(), done)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        B, k = self.batch_size[0], self.rules.k
        a = tensordict.get("action").reshape(B).long()
        c = self._cell
        rows = torch.arange(B, device=self.device)
        reward = self._base_reward[a, c]
        rock = self._sampled[a, c]                                   # (B,), -1: no rock sampled
        at = rock.clamp_min(0)
        was_good = (rock >= 0) & (self._rocks[rows, at] == 1)
        reward = reward + torch.where(rock >= 0, torch.where(was_good, 10.0, -10.0), 0.0)
        # Functional, not in place: earlier tensordicts hold views of the old rocks.
        hit = torch.nn.functional.one_hot(at, k).bool() & (rock >= 0).unsqueeze(-1)
        self._rocks = self._rocks.masked_fill(hit, 0)
        terminated = self._exits[a, c]
        self._cell = self._next_cell[a, c]
        # Check_i reads rock i from the cell after the action (a Check does not move).
        checked = self._checked[a]
        ci = checked.clamp_min(0)
        right = torch.rand(B, generator=self.rng, device=self.device) < self._accuracy[self._cell, ci]
        truth = torch.where(self._rocks[rows, ci] == 1, GOOD, BAD)
        reading = torch.where(right, truth, GOOD + BAD - truth)
        obs = torch.full((B, k), NONE, dtype=torch.long, device=self.device)
        obs[rows, ci] = torch.where(checked >= 0, reading, obs[rows, ci])
        self._obs = obs
        self._t = self._t + 1
        truncated = (self._t >= self.max_steps) & ~terminated
        falses = torch.zeros(B, 1, dtype=torch.bool, device=self.device)
        done = {"reward": reward.unsqueeze(-1), "done": (terminated | truncated).unsqueeze(-1),
                "terminated": terminated.unsqueeze(-1), "truncated": truncated.unsqueeze(-1)}
        return self._td(obs.clone(), falses, done)

    # ------------------------------------------------------------------ state for checkpoints
    def state(self) -> dict[str, torch.Tensor]:
        """Everything needed to continue the envs exactly: cells, rocks, step counts, the last
        observations and the generator."""
        return {"cell": self._cell, "rocks": self._rocks, "t": self._t, "obs": self._obs,
                "rng": self.rng.get_state()}

    def load_state(self, state: dict[str, torch.Tensor]) -> None:
        self._cell, self._rocks, self._t, self._obs = (state[k].to(self.device) for k in ("cell", "rocks", "t", "obs"))
        self.rng.set_state(state["rng"])

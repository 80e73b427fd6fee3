"""RockSample(n, k) (Smith & Simmons, "Heuristic search value iteration for POMDPs", UAI 2004):
its instances, its rules as small tables, its correlated-rock prior and its model
(docs/model.md, "RockSample").

The rules live in :class:`RockSample`'s tables, indexed by action ``a`` and the robot's cell
``c = x * n + y`` before the action, and nothing else defines them: :meth:`RockSample.model`
expands them over the ``2^k`` rock configurations into a
:class:`~dbelief.core.model.FactoredPOMDP` (for the exact filter and the planners), and
:class:`~dbelief.domains.rocksample.env.RockSampleEnv` indexes them per env (its fast sampler).

- ``next_cell[a, c]``: the robot's cell after ``a`` (a move off the grid North, South or West
  stays);
- ``base_reward[a, c]``: the reward that does not depend on the rocks (+10 for the exit East,
  -100 for a move off the grid, -100 for Sample on a cell without a rock, else 0);
- ``exits[a, c]``: the step ends the episode (East from ``x = n - 1``);
- ``sampled[a, c]``: the rock that ``a`` samples (Sample on a rock's cell), else ``-1``;
- ``checked[a]``: the rock that ``a`` checks (``Check_i``), else ``-1``;
- ``accuracy[i, c]``: ``P(the check of rock i from cell c is right) = (1 + 2^(-d / d0)) / 2``.

Rock values: 0 bad, 1 good. Observations of rock ``i``: 0 none, 1 good, 2 bad.
"""

from __future__ import annotations

import itertools
import math
import random
from collections.abc import Sequence

import torch

from dbelief.core.knowledge import Knowledge, pairwise_lift
from dbelief.core.model import FactoredPOMDP

__all__ = ["RockSample", "INSTANCES", "ACTIONS_MOVE", "NONE", "GOOD", "BAD", "default_groups",
           "rocksample"]

#: The movement actions, in index order; then Sample (4) and Check_0 .. Check_{k-1} (5 ..).
ACTIONS_MOVE = ("north", "east", "south", "west")
SAMPLE = 4
#: Rock observations.
NONE, GOOD, BAD = 0, 1, 2

#: The published instances: ``name: (n, start, rocks)`` (as in Smith's generators and the
#: SARSOP example files).
INSTANCES = {
    "7_8": (7, (0, 3), ((2, 0), (0, 1), (3, 1), (6, 3), (2, 4), (3, 4), (5, 5), (1, 6))),
    "11_11": (11, (0, 5), ((0, 3), (0, 7), (1, 8), (2, 4), (3, 3), (3, 8), (4, 3), (5, 8), (6, 1),
                           (9, 3), (9, 9))),
}

#: Above this many entries (actions x cells x rock configurations) :meth:`RockSample.model`
#: refuses: each of its tables would take more than 2 GB.
MAX_MODEL_ENTRIES = 2 ** 28


def default_groups(rocks: Sequence[Sequence[int]]) -> list[list[int]]:
    """The default groups of correlated rocks (docs/model.md, "Correlated rocks"): the lowest
    rock not yet grouped is paired with its nearest ungrouped rock (Euclidean distance, ties to
    the lower index), until at most one is left; a last lone rock joins the group of its
    nearest rock (a group of 3). One rock alone is a group of its own."""
    k = len(rocks)
    free = list(range(k))
    groups: list[list[int]] = []
    dist = lambda i, j: math.dist(rocks[i], rocks[j])  # noqa: E731
    while len(free) >= 2:
        i = free.pop(0)
        j = min(free, key=lambda j: (dist(i, j), j))
        free.remove(j)
        groups.append([i, j])
    if free:
        last = free[0]
        if groups:
            near = min((r for g in groups for r in g), key=lambda r: (dist(last, r), r))
            next(g for g in groups if near in g).append(last)
        else:
            groups.append([last])
    return [sorted(g) for g in groups]


class RockSample:
    """RockSample(n, k) with an optional correlated prior (module docstring; docs/model.md,
    "RockSample").

    Args:
        n: the grid's side (``n >= 2``).
        rocks: ``k >= 1`` distinct cells ``(x, y)`` inside the grid.
        start: the robot's start cell ``(x, y)``.
        correlation: ``c`` in ``[0.5, 1]``: within a group, each rock is good with probability
            ``c`` given its group's hidden bit ``z = 1`` and ``1 - c`` given ``z = 0``
            (``z`` is 1 with probability 1/2). 0.5: independent rocks (the standard instance).
        groups: the groups, a list of lists of rock indices (each rock at most once; a rock in
            no group is on its own); ``None``: :func:`default_groups`.
        d0: the sensor's half-efficiency distance.
        discount: ``γ`` of the reported discounted return.
        name: the instance's name (for messages and records).

    Raises:
        ValueError: naming the key (``env.rocks``, ``env.start_cell``, ``env.correlation``,
            ``env.groups``, ``env.n``) of what is wrong.

    Examples:
        >>> rs = RockSample.instance("7_8")
        >>> rs.n, rs.k, rs.n_actions, rs.start
        (7, 8, 13, (0, 3))
        >>> rs.next_cell[1, rs.cell(6, 3)].item(), rs.exits[1, rs.cell(6, 3)].item()  # East at x = 6
        (45, True)
        >>> round(rs.accuracy[0, rs.cell(2, 0)].item(), 3)  # checking rock 0 from its own cell
        1.0
    """

    def __init__(self, n: int, rocks: Sequence[Sequence[int]], start: Sequence[int],
                 correlation: float = 0.5, groups: Sequence[Sequence[int]] | None = None,
                 d0: float = 20.0, discount: float = 0.95, name: str | None = None):
        if isinstance(n, bool) or not isinstance(n, int) or n < 2:
            raise ValueError(f"env.n must be an integer >= 2, got {n!r}")
        self.n = n
        try:
            cells = [tuple(int(v) for v in r) for r in rocks]
        except (TypeError, ValueError):
            raise ValueError(f"env.rocks must be a list of [x, y] cells, got {rocks!r}") from None
        if not cells or any(len(r) != 2 for r in cells):
            raise ValueError(f"env.rocks must be a non-empty list of [x, y] cells, got {rocks!r}")
        for i, (x, y) in enumerate(cells):
            if not (0 <= x < n and 0 <= y < n):
                raise ValueError(f"env.rocks: rock {i} at ({x}, {y}) is outside the {n} x {n} grid")
        seen: dict[tuple, int] = {}
        for i, r in enumerate(cells):
            if r in seen:
                raise ValueError(f"env.rocks: rocks {seen[r]} and {i} are both on cell {r}")
            seen[r] = i
        self.rocks = tuple(cells)
        self.k = len(cells)
        if len(start) != 2 or not all(0 <= int(v) < n for v in start):
            raise ValueError(f"env.start_cell must be a cell [x, y] inside the {n} x {n} grid, got {start!r}")
        self.start = (int(start[0]), int(start[1]))
        if isinstance(correlation, bool) or not isinstance(correlation, (int, float)) \
                or not 0.5 <= float(correlation) <= 1.0:
            raise ValueError(f"env.correlation must be in [0.5, 1], got {correlation!r}")
        self.correlation = float(correlation)
        self.groups = self._check_groups(default_groups(cells) if groups is None else groups)
        if not (isinstance(d0, (int, float)) and d0 > 0):
            raise ValueError(f"env.d0 must be > 0, got {d0!r}")
        self.d0 = float(d0)
        if not (isinstance(discount, (int, float)) and 0 < discount <= 1):
            raise ValueError(f"env.discount must be in (0, 1], got {discount!r}")
        self.discount = float(discount)
        self.name = name or f"{n}_{self.k}"
        self._tables()

    def _check_groups(self, groups) -> tuple[tuple[int, ...], ...]:
        try:
            gs = [tuple(int(i) for i in g) for g in groups]
        except (TypeError, ValueError):
            raise ValueError(f"env.groups must be a list of lists of rock indices, got {groups!r}") from None
        used: dict[int, int] = {}
        for gi, g in enumerate(gs):
            if not g:
                raise ValueError(f"env.groups: group {gi} is empty")
            for i in g:
                if not 0 <= i < self.k:
                    raise ValueError(f"env.groups: rock {i} in group {gi} does not exist (rocks 0..{self.k - 1})")
                if i in used:
                    where = "twice in group" if used[i] == gi else f"in groups {used[i]} and"
                    raise ValueError(f"env.groups: rock {i} is {where} {gi}")
                used[i] = gi
        gs += [(i,) for i in range(self.k) if i not in used]
        return tuple(gs)

    # ------------------------------------------------------------------ instances
    @classmethod
    def instance(cls, name: str, **kwargs) -> RockSample:
        """A named instance: a published one (``"7_8"``, ``"11_11"``) or ``"<n>_<k>"`` with the
        rocks drawn by :meth:`generate` (``map_seed`` in ``kwargs``, default 0)."""
        if name in INSTANCES:
            kwargs.pop("map_seed", None)
            n, start, rocks = INSTANCES[name]
            return cls(n, rocks, start, name=name, **kwargs)
        parts = str(name).split("_")
        if len(parts) != 2 or not all(p.isdigit() for p in parts):
            raise ValueError(f"env.instance must be one of {', '.join(INSTANCES)} or '<n>_<k>' "
                             f"(e.g. 15_15), got {name!r}")
        return cls.generate(int(parts[0]), int(parts[1]), **kwargs)

    @classmethod
    def generate(cls, n: int, k: int, map_seed: int = 0, **kwargs) -> RockSample:
        """``k`` rocks at distinct cells drawn from ``map_seed`` (Python's ``random``, the same on
        every machine), none in the last column; the start ``(0, n // 2)``."""
        if isinstance(n, bool) or not isinstance(n, int) or n < 2:
            raise ValueError(f"env.n must be an integer >= 2, got {n!r}")
        if isinstance(k, bool) or not isinstance(k, int) or not 1 <= k <= n * (n - 1):
            raise ValueError(f"env.k must be an integer in 1..{n * (n - 1)} (the cells outside the "
                             f"last column), got {k!r}")
        cells = [(x, y) for x in range(n - 1) for y in range(n)]
        rocks = random.Random(int(map_seed)).sample(cells, k)
        return cls(n, rocks, (0, n // 2), name=f"{n}_{k}", **kwargs)

    # ------------------------------------------------------------------ the rules' tables
    @property
    def n_actions(self) -> int:
        """``A = 5 + k``: four moves, Sample, a Check per rock."""
        return SAMPLE + 1 + self.k

    @property
    def n_cells(self) -> int:
        return self.n * self.n

    @property
    def action_names(self) -> tuple[str, ...]:
        return (*ACTIONS_MOVE, "sample", *(f"check_{i}" for i in range(self.k)))

    def cell(self, x: int, y: int) -> int:
        """The context of cell ``(x, y)``: ``x * n + y``."""
        return x * self.n + y

    def _tables(self) -> None:
        n, A, C = self.n, self.n_actions, self.n_cells
        x = torch.arange(C) // n
        y = torch.arange(C) % n
        nxt = torch.arange(C).repeat(A, 1)
        reward = torch.zeros(A, C, dtype=torch.float64)
        exits = torch.zeros(A, C, dtype=torch.bool)
        # (dx, dy) of North, East, South, West; East from the last column is the exit.
        for a, (dx, dy) in enumerate(((0, 1), (1, 0), (0, -1), (-1, 0))):
            x2, y2 = x + dx, y + dy
            inside = (x2 >= 0) & (x2 < n) & (y2 >= 0) & (y2 < n)
            out_east = x2 >= n
            nxt[a] = torch.where(inside, x2 * n + y2, nxt[a])
            reward[a] = torch.where(out_east, 10.0, torch.where(inside, 0.0, -100.0))
            exits[a] = out_east
        rock_at = torch.full((C,), -1, dtype=torch.long)
        for i, (rx, ry) in enumerate(self.rocks):
            rock_at[self.cell(rx, ry)] = i
        sampled = torch.full((A, C), -1, dtype=torch.long)
        sampled[SAMPLE] = rock_at
        reward[SAMPLE] = torch.where(rock_at < 0, -100.0, 0.0)
        checked = torch.full((A,), -1, dtype=torch.long)
        checked[SAMPLE + 1:] = torch.arange(self.k)
        rx = torch.tensor([r[0] for r in self.rocks], dtype=torch.float64)
        ry = torch.tensor([r[1] for r in self.rocks], dtype=torch.float64)
        d = torch.sqrt((rx.view(-1, 1) - x.double()) ** 2 + (ry.view(-1, 1) - y.double()) ** 2)
        self.next_cell, self.base_reward, self.exits = nxt, reward, exits
        self.sampled, self.checked, self.rock_at = sampled, checked, rock_at
        self.accuracy = (1.0 + torch.pow(2.0, -d / self.d0)) / 2.0          # (k, C)

    # ------------------------------------------------------------------ the prior and knowledge
    def configurations(self) -> torch.Tensor:
        """``(2^k, k)`` int64: rock ``i``'s value in configuration ``m`` is bit ``i`` of ``m``."""
        m = torch.arange(2 ** self.k)
        return (m.unsqueeze(-1) >> torch.arange(self.k)) & 1

    def prior(self) -> torch.Tensor:
        """The joint prior over the ``2^k`` configurations, ``(2^k,)`` float64: per group,
        ``1/2 Π c^{r_i} (1-c)^{1-r_i} + 1/2 Π (1-c)^{r_i} c^{1-r_i}`` (the mixture over ``z``)."""
        r = self.configurations().double()
        c = self.correlation
        p = torch.ones(r.shape[0], dtype=torch.float64)
        for g in self.groups:
            rg = r[:, list(g)]
            good = (c ** rg * (1 - c) ** (1 - rg)).prod(-1)
            bad = ((1 - c) ** rg * c ** (1 - rg)).prod(-1)
            p = p * 0.5 * (good + bad)
        return p / p.sum()

    def pair_agreement(self) -> float:
        """``P(r_i = r_j)`` for two rocks of one group: ``c^2 + (1 - c)^2``."""
        c = self.correlation
        return c * c + (1 - c) * (1 - c)

    def knowledge(self) -> dict[tuple[str, str], torch.Tensor]:
        """The pairwise knowledge ``P(r_j | r_i)`` (paper Eq. 5) of the prior: ``[[s, 1-s], [1-s,
        s]]``, ``s = c^2 + (1-c)^2``, for two rocks of one group; uniform for two of different
        groups (the prior makes them independent), every matrix ``(2, 2)``."""
        s = self.pair_agreement()
        same = torch.tensor([[s, 1 - s], [1 - s, s]], dtype=torch.float64)
        free = torch.full((2, 2), 0.5, dtype=torch.float64)
        group_of = {i: gi for gi, g in enumerate(self.groups) for i in g}
        names = self.attributes
        return {(names[i], names[j]): same if group_of[i] == group_of[j] else free
                for i, j in itertools.permutations(range(self.k), 2)}

    @property
    def attributes(self) -> tuple[str, ...]:
        """The rock attributes ``r0 .. r{k-1}``."""
        return tuple(f"r{i}" for i in range(self.k))

    # ------------------------------------------------------------------ the factored parts
    def observation_tables(self) -> torch.Tensor:
        """``Z[i, a, c, f, o] = P(o_i = o | r_i = f, a, c)``, ``(k, A, C, 2, 3)`` float64:
        ``none`` for sure, but after ``Check_i``: ``good``/``bad``, right with ``accuracy[i, c]``."""
        k, A, C = self.k, self.n_actions, self.n_cells
        Z = torch.zeros(k, A, C, 2, 3, dtype=torch.float64)
        Z[..., NONE] = 1.0
        for i in range(k):
            acc = self.accuracy[i]
            a = SAMPLE + 1 + i
            Z[i, a, :, :, NONE] = 0.0
            Z[i, a, :, 1, GOOD], Z[i, a, :, 1, BAD] = acc, 1 - acc
            Z[i, a, :, 0, GOOD], Z[i, a, :, 0, BAD] = 1 - acc, acc
        return Z

    def factored_transitions(self) -> torch.Tensor:
        """``T[i, a, c, f, f']``, ``(k, A, C, 2, 2)`` float64: the identity, but Sample on rock
        ``i``'s cell makes it bad."""
        k, A, C = self.k, self.n_actions, self.n_cells
        T = torch.eye(2, dtype=torch.float64).expand(k, A, C, 2, 2).clone()
        for i, (x, y) in enumerate(self.rocks):
            T[i, SAMPLE, self.cell(x, y)] = torch.tensor([[1.0, 0.0], [1.0, 0.0]])
        return T

    # ------------------------------------------------------------------ the model
    def model(self) -> FactoredPOMDP:
        """The :class:`~dbelief.core.model.FactoredPOMDP`: hidden states the ``2^k`` rock
        configurations, context the robot's cell (attributes ``x``, ``y``), one successor per
        step; the factored transitions, the pairwise knowledge (:meth:`knowledge`) and the
        support ``K`` (its :func:`~dbelief.core.knowledge.pairwise_lift`) given, not derived.

        Raises:
            ValueError: where the tables (``A x C x 2^k`` entries each) would exceed
                ``MAX_MODEL_ENTRIES``.
        """
        A, C, N, k = self.n_actions, self.n_cells, 2 ** self.k, self.k
        if A * C * N > MAX_MODEL_ENTRIES:
            raise ValueError(
                f"env: RockSample({self.n}, {k})'s model has {A * C * N:,} entries per table "
                f"(actions x cells x 2^{k}); the joint over rocks is out of reach here: use "
                "filter=factored or filter=projected with a learner that needs no model")
        states = self.configurations()
        m = torch.arange(N)
        rock = self.sampled.view(A, C, 1)                       # (A, C, 1)
        bit = torch.where(rock >= 0, torch.ones_like(rock) << rock.clamp_min(0), torch.zeros_like(rock))
        good = (m.view(1, 1, N) & bit) > 0                      # sampling a good rock
        successor = (m.view(1, 1, N) & ~bit).unsqueeze(-1)      # the sampled rock becomes bad
        rock_reward = torch.where(rock >= 0, torch.where(good, 10.0, -10.0), torch.zeros(()))
        reward = (self.base_reward.view(A, C, 1) + rock_reward.double()).unsqueeze(-1)
        terminated = self.exits.view(A, C, 1, 1).expand(A, C, N, 1)
        next_context = self.next_cell.view(A, C, 1, 1).expand(A, C, N, 1)
        start = torch.zeros(N, C, dtype=torch.float64)
        start[:, self.cell(*self.start)] = self.prior()
        Z = self.observation_tables()
        T = self.factored_transitions()
        knowledge = self.knowledge()
        names = self.attributes
        return FactoredPOMDP(
            attributes={a: 2 for a in names}, actions=self.action_names, states=states,
            contexts={"x": self.n, "y": self.n}, successor=successor,
            prob=torch.ones(1, 1, N, 1, dtype=torch.float64), next_context=next_context,
            reward=reward, terminated=terminated,
            observation={a: Z[i] for i, a in enumerate(names)},
            observation0={a: torch.tensor([[1.0, 0.0, 0.0], [1.0, 0.0, 0.0]], dtype=torch.float64)
                          for a in names},
            start=start, factored_transition={a: T[i] for i, a in enumerate(names)},
            knowledge=knowledge, support=pairwise_lift(Knowledge(knowledge, names), states),
            discount=self.discount,
        )


def _instance_from_int(value: int) -> str:
    """The instance name behind an int: Hydra reads the override ``env.instance=7_8`` as the
    number 78 (an underscore may group digits), so a published name, or ``<n>_<n>`` written as
    the digits of ``n`` twice, is recovered; any other number is refused, saying how to write it."""
    digits = str(value)
    for name in INSTANCES:
        if name.replace("_", "") == digits:
            return name
    half = len(digits) // 2
    if len(digits) % 2 == 0 and digits[:half] == digits[half:] and not digits.startswith("0"):
        return f"{digits[:half]}_{digits[half:]}"
    raise ValueError(f"env.instance={value}: the command line reads n_k as the number {value}; "
                     "write env.instance=null env.n=<n> env.k=<k> (or env.instance='\"<n>_<k>\"')")


def rocksample(instance: str | None = None, n: int | None = None, k: int | None = None,
               map_seed: int = 0, **kwargs) -> RockSample:
    """The RockSample of an env config: ``instance`` (``7_8``, ``11_11``, ``<n>_<k>``), or ``n``
    and ``k`` (rocks drawn from ``map_seed``), or ``n``, ``rocks`` and ``start`` given;
    ``kwargs`` are :class:`RockSample`'s other arguments."""
    if isinstance(instance, int) and not isinstance(instance, bool):
        instance = _instance_from_int(instance)
    if instance is not None:
        if n is not None or k is not None:
            raise ValueError("env.instance: give either env.instance or env.n and env.k, not both")
        for key, what in (("rocks", "rocks"), ("start", "start_cell")):
            if kwargs.pop(key, None) is not None:
                raise ValueError(f"env.{what}: an instance has its own; set env.instance=null "
                                 "and env.n to give a layout of your own")
        return RockSample.instance(str(instance), map_seed=map_seed, **kwargs)
    if "rocks" in kwargs and kwargs["rocks"] is not None:
        if n is None:
            raise ValueError("env.n: given env.rocks, the grid's side env.n is needed")
        start = kwargs.pop("start", None)
        rocks = kwargs.pop("rocks")
        if k is not None and k != len(rocks):
            raise ValueError(f"env.k={k} but env.rocks lists {len(rocks)} rocks")
        return RockSample(n, rocks, (0, n // 2) if start is None else start, **kwargs)
    kwargs.pop("rocks", None)
    if n is None or k is None:
        raise ValueError("env.instance: give env.instance (7_8, 11_11, <n>_<k>) or env.n and env.k")
    if kwargs.get("start") is not None:
        raise ValueError("env.start_cell: a drawn instance starts at (0, n // 2); give env.rocks too")
    kwargs.pop("start", None)
    return RockSample.generate(n, k, map_seed=map_seed, **kwargs)

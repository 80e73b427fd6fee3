"""Tabular Q-learning on quantized beliefs, the paper's learner (Section IV, model §7),
vectorized over the batch of envs."""

from __future__ import annotations

import copy
import math
from collections.abc import Mapping
from typing import Protocol

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase, TensorDictSequential
from torchrl.data import Categorical

from dbelief.rl.learners.base import EpsilonSchedule, Learner, SeededEGreedy, greedy
from dbelief.rl.qtable import DigitKeyTable
from dbelief.rl.transforms import belief_key

__all__ = ["KeyIndex", "TabularActor", "TabularQLearner"]

#: Where the actor leaves the quantized key ``(B, n_digits)`` it acted on and its table row
#: ``(B,)`` (-1: unseen), for inspection: :meth:`TabularQLearner.update` computes the key of a
#: transition from the transition itself, whatever these entries say.
KEY, ROW = "table_key", "table_row"
#: What the table is keyed by (``learner.key``): the paper's quantized belief, the true cell (the
#: fully observable upper bound of this learner) or the belief's most likely cell.
KEYS = ("belief", "true_state", "ml_cell")


class KeyIndex(Protocol):
    """The key → row map of the Q-table: rows are dense ids ``0, 1, ...`` in order of
    arrival, and a key's row never changes. :class:`~dbelief.rl.qtable.DigitKeyTable` is the
    one in use; any object with these methods can replace it
    (:meth:`TabularQLearner.make_index`)."""

    def lookup(self, digits: torch.Tensor) -> torch.Tensor:
        """Rows ``(B,)`` of the keys ``(B, n_digits)``, -1 where unseen."""

    def add(self, digits: torch.Tensor) -> torch.Tensor:
        """Rows ``(B,)`` of the keys, giving unseen ones the next free rows."""

    def __len__(self) -> int: ...

    def nbytes(self) -> int: ...

    def state_dict(self) -> dict: ...

    def load_state_dict(self, state: dict) -> None: ...


class TabularActor(TensorDictModuleBase):
    """The greedy half of the tabular policy: the quantized key of each env's belief (model §7),
    its Q-values, and their argmax with ties broken at random (the learner's generator).

    Reads what the learner's key is made of (:attr:`TabularQLearner.key_in_keys`: the belief
    keys and the model's context attributes, by their names); writes ``"action"``,
    ``"action_value"`` ``(B, A)`` and the key and row it looked up (``"table_key"``,
    ``"table_row"``).
    """

    def __init__(self, learner: TabularQLearner):
        super().__init__()
        self.in_keys = list(learner.key_in_keys)
        self.out_keys = ["action", "action_value", KEY, ROW]
        self.learner = learner

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        learner = self.learner
        digits = learner.digits(tensordict)
        rows = learner.rows(digits)
        q = learner.q_values(rows)
        return tensordict.update({"action": greedy(q, learner.rng), "action_value": q,
                                  KEY: digits, ROW: rows})


class TabularQLearner(Learner):
    """Q-learning over the quantized belief key (model §7).

    The key is each belief probability of the model's attributes quantized as
    ``floor(levels · b + 0.5)``, followed by the values of the model's context attributes
    (fetch: the heading, then the holding flag). Unseen keys have Q = 0. The table grows as
    keys appear. α decays by ``alpha_decay`` every ``alpha_decay_every`` training episodes; ε
    is linear (:class:`~dbelief.rl.learners.base.EpsilonSchedule`). A truncated episode
    bootstraps from its last observation, a terminated one does not.

    Batched update: where several envs update the same ``(key, action)`` in one step, the
    entry moves by α times their mean TD error (one update toward the mean target), so a batch
    never overshoots the way a sum of B updates would.

    :attr:`policy` is ``TensorDictSequential(TabularActor, SeededEGreedy)``: greedy on the
    table with random tie-breaking, then ε-greedy while exploring (TorchRL's
    ``EGreedyModule`` on the learner's generator, its ε set from the schedule whenever the
    episode count changes: :meth:`set_progress`, :meth:`load_state_dict`).

    Args:
        sizes: number of values of each belief attribute, e.g. ``{"x": 13, "y": 13, "l": 4}``
            (default: the model's).
        n_actions: size of the action space.
        total_episodes: training episodes, for the ε schedule.
        alpha, alpha_decay, alpha_decay_every, gamma, epsilon_start, epsilon_end,
            epsilon_fraction, levels, key, alpha_decay_count, q_init: see
            ``conf/learner/tabular.yaml``. ``q_init`` (``None``: 0, model §7) is the value of
            every (key, action) not yet updated. ``key="true_state"`` and ``"ml_cell"`` key
            by a cell ``(x, y)``: they need attributes named ``x`` and ``y`` (the fetch grid's).
        seed: seed of the learner's generator (exploration and tie-breaking).
        device: torch device of the table.
        model: the :class:`~dbelief.core.model.FactoredPOMDP` the beliefs are over
            (:func:`~dbelief.rl.builders.make_learner` passes the env's): its attribute sizes
            and context attributes.
        contexts: the context attributes ``{name: size}`` read into the key, in order
            (default: ``model.context_sizes``; none without a model).
    """

    name = "tabular"

    def __init__(
        self,
        sizes: Mapping[str, int] | None = None,
        n_actions: int = 4,
        total_episodes: int = 20000,
        alpha: float = 0.1,
        alpha_decay: float = 0.9,
        alpha_decay_every: int = 500,
        alpha_decay_count: int | None = None,
        gamma: float = 1.0,
        epsilon_start: float = 1.0,
        epsilon_end: float = 0.05,
        epsilon_fraction: float = 0.5,
        levels: int = 10,
        key: str = "belief",
        q_init: float | None = None,
        seed: int = 0,
        device=None,
        model=None,
        contexts: Mapping[str, int] | None = None,
    ):
        if not 0 < float(alpha) <= 1:
            raise ValueError(f"alpha must be in (0, 1], got {alpha!r}")
        if not 0 < float(alpha_decay) <= 1:
            raise ValueError(f"alpha_decay must be in (0, 1], got {alpha_decay!r}")
        if not (isinstance(alpha_decay_every, int) and alpha_decay_every >= 1):
            raise ValueError(f"alpha_decay_every must be an integer >= 1, got {alpha_decay_every!r}")
        if alpha_decay_count is not None:
            if not (isinstance(alpha_decay_count, int) and alpha_decay_count >= 1):
                raise ValueError(f"alpha_decay_count must be an integer >= 1 or null, got {alpha_decay_count!r}")
            # The same number of decays spread over whatever budget the run has.
            alpha_decay_every = max(1, int(total_episodes) // alpha_decay_count)
        if not 0 <= float(gamma) <= 1:
            raise ValueError(f"gamma must be in [0, 1], got {gamma!r}")
        if not (isinstance(levels, int) and levels >= 1):
            raise ValueError(f"levels must be an integer >= 1, got {levels!r}")
        if key not in KEYS:
            raise ValueError(f"key must be one of {KEYS}, got {key!r}")
        if q_init is not None and not (isinstance(q_init, (int, float)) and math.isfinite(q_init)):
            raise ValueError(f"q_init must be a finite number or null, got {q_init!r}")
        if sizes is None:
            if model is None:
                raise ValueError("sizes or model is needed: the belief attributes and their sizes")
            sizes = model.sizes
        if contexts is None:
            contexts = model.context_sizes if model is not None else {}
        sizes, contexts = dict(sizes), dict(contexts)
        if key != "belief" and not {"x", "y"} <= set(sizes):
            raise ValueError(f"key={key} keys the table by a grid cell (x, y), which this model "
                             f"has not (its attributes are {list(sizes)}); use key=belief")
        self.q_init = 0.0 if q_init is None else float(q_init)
        self.key = key
        self.attributes = tuple(sizes)
        self.context_names = tuple(contexts)
        self.n_actions = n_actions
        self.alpha0, self.alpha_decay, self.alpha_every = float(alpha), float(alpha_decay), alpha_decay_every
        self.gamma = float(gamma)
        self.levels = levels
        self.epsilon = EpsilonSchedule(epsilon_start, epsilon_end, epsilon_fraction, total_episodes)
        self.device = torch.device(device or "cpu")
        # Every digit below the base: the quantized beliefs 0..levels, each context attribute
        # 0..size - 1 (so the context values stay distinct whatever `levels` is).
        widest = max(contexts.values(), default=2)
        if key == "belief":
            n_digits, base = sum(sizes.values()) + len(contexts), max(levels + 1, widest)
        else:  # a cell (x, y) with the context
            n_digits, base = 2 + len(contexts), max(sizes["x"], sizes["y"], widest)
        self.index: KeyIndex = self.make_index(n_digits, base=base)
        self.q = self._new_table(1024)
        self.rng = torch.Generator(device=self.device)
        self.rng.manual_seed(int(seed))
        self.episodes = 0
        # The last lookup (index, keys, rows, probe stops, index version): see _lookup.
        self._last = None
        # Actor, then ε-greedy: both draw from self.rng (tie-breaking noise, then the coins and
        # the random actions), in that order, so the checkpoint's "rng" is all the policy's
        # randomness.
        self.explore = SeededEGreedy(Categorical(n_actions, device=self.device), self.eps,
                                     generator=self.rng)
        self._policy = TensorDictSequential(TabularActor(self), self.explore)

    def make_index(self, n_digits: int, base: int) -> KeyIndex:
        """The key → row map (:class:`KeyIndex`) of keys of ``n_digits`` base-``base`` digits."""
        return DigitKeyTable(n_digits, base=base, device=self.device)

    @property
    def policy(self) -> TensorDictSequential:
        return self._policy

    # ------------------------------------------------------------------ schedules
    @property
    def alpha(self) -> float:
        return self.alpha0 * self.alpha_decay ** (self.episodes // self.alpha_every)

    @property
    def eps(self) -> float:
        return self.epsilon(self.episodes)

    def set_progress(self, episodes: int) -> None:
        self.episodes = int(episodes)
        self.explore.set_eps(self.eps)

    # ------------------------------------------------------------------ keys
    @property
    def key_in_keys(self) -> list:
        """The tensordict entries the key is made of: the belief keys (``key=belief``,
        ``ml_cell``) or the true cell ``("state", "x" | "y")`` (``true_state``), then the
        context attributes by name."""
        if self.key == "true_state":
            cell = [("state", "x"), ("state", "y")]
        elif self.key == "ml_cell":
            cell = [belief_key("x"), belief_key("y")]
        else:
            cell = [belief_key(a) for a in self.attributes]
        return [*cell, *self.context_names]

    def digits(self, td: TensorDictBase) -> torch.Tensor:
        """The state's key, int64: ``(B, sum(M) + n_contexts)`` quantized belief digits with
        the context attributes' values for ``key="belief"`` (model §7); ``(B, 2 + n_contexts)``
        cell and context for the other keys (``true_state``: the env's ``("state", "x" |
        "y")``, which needs an env made with ``return_state=True``; ``ml_cell``: the mode of
        ``b_x`` and of ``b_y``, the first index on ties)."""
        context = [td.get(name) for name in self.context_names]
        if self.key == "belief":
            beliefs = [td.get(belief_key(a)) for a in self.attributes]
            # One quantization over the concatenated beliefs, written with the context into
            # one int64 row (the float -> int64 copy truncates, as .long() does).
            b = torch.cat(beliefs, dim=-1)  # a new tensor, so the quantization runs in place
            n = b.shape[-1]
            out = torch.empty(*b.shape[:-1], n + len(context), dtype=torch.long, device=b.device)
            out[..., :n] = b.mul_(self.levels).add_(0.5).floor_()
            # Only the digits are clamped (to 0..levels): the context values stay distinct
            # whatever `levels` is. After the cast, so that whatever a belief holds (NaN, inf)
            # its digits stay in range for the table's packing.
            out[..., :n].clamp_(0, self.levels)
            for j, v in enumerate(context):
                out[..., n + j] = v
            return out
        if self.key == "true_state":
            state = td.get("state", None)
            if state is None:
                raise ValueError("learner.key=true_state needs the true state in the tensordict "
                                 "(an env made with return_state=True)")
            cell = [state.get(a).long().unsqueeze(-1) for a in ("x", "y")]
        else:
            cell = [td.get(belief_key(a)).argmax(-1, keepdim=True) for a in ("x", "y")]
        return torch.cat([*cell, *(v.long().unsqueeze(-1) for v in context)], dim=-1)

    def _new_table(self, rows: int, dtype=None) -> torch.Tensor:
        """A Q-table of ``rows`` keys, ``(rows, n_actions)``, every entry ``q_init``."""
        return torch.full((rows, self.n_actions), self.q_init, dtype=dtype, device=self.device)

    def q_values(self, rows: torch.Tensor) -> torch.Tensor:
        seen = rows >= 0
        q = self.q.index_select(0, rows.clamp_min(0).reshape(-1)).view(*rows.shape, self.n_actions)
        # An unseen row reads q_init (index_select copied, so filling in place is safe).
        return q.masked_fill_(~seen.unsqueeze(-1), self.q_init)

    # ------------------------------------------------------------------ Learner
    def _probe(self, digits: torch.Tensor) -> tuple:
        """``(rows, stops, version)`` of ``digits``: the index's ``probe_digits`` where it has
        one (:meth:`DigitKeyTable.probe_digits <dbelief.rl.qtable.DigitKeyTable.probe_digits>`),
        else its ``lookup`` with ``stops = version = None``."""
        probe = getattr(self.index, "probe_digits", None)
        if probe is None:
            return self.index.lookup(digits), None, None
        return probe(digits)

    def _lookup(self, digits: torch.Tensor) -> tuple:
        """``(rows, stops, version)`` of ``digits`` as :meth:`_probe` answers them, reusing the
        learner's last lookup row by row where the key is the same: the next-state keys of
        the last :meth:`update` (after a step every env that was not reset has exactly that
        key), or the last call's (the update of a step looks up the keys its policy looked
        up). Keys are never removed and ids never change, so a found row stays valid, and an
        unseen key's row and probe stop stay valid while the index is at the version of that
        lookup (nothing was added since); only the other rows are looked up again. What is
        reused is checked against the keys themselves, not against where they came from."""
        rows, stops, version = self._reuse(digits)
        self._last = (self.index, digits.clone(), rows, stops, version)
        return rows.clone(), stops, version

    def _reuse(self, digits: torch.Tensor) -> tuple:
        last = self._last
        if last is None or last[0] is not self.index or last[1].shape != digits.shape:
            return self._probe(digits)
        _, prev, rows, stops, version = last
        redo = (prev != digits).any(-1)
        if version is None or version != self.index.version:
            redo |= rows < 0
            # the unseen rows are all looked up again below, at the index's version now
            stops = None if version is None else torch.full_like(rows, -1)
            version = None if version is None else self.index.version
        if not bool(redo.any()):
            return rows, stops, version
        idx = redo.nonzero().squeeze(-1)
        found, at, version = self._probe(digits.index_select(0, idx))
        rows = rows.index_copy(0, idx, found)
        stops = None if stops is None else stops.index_copy(0, idx, at)
        return rows, stops, version

    def rows(self, digits: torch.Tensor) -> torch.Tensor:
        """Row ids of ``digits`` ``(B,)``, -1 where unseen (:meth:`_lookup`)."""
        return self._lookup(digits)[0]

    def _add_rows(self, transition: TensorDictBase) -> torch.Tensor:
        """Row ids of the transition's keys, adding the unseen ones. The keys are computed
        from the transition itself and looked up as :meth:`_lookup` does; the unseen ones are
        added from where their probes stopped (the ids are those of adding them all: a key
        that was found has every part already in the index)."""
        digits = self.digits(transition)
        rows, stops, version = self._lookup(digits)
        miss = rows < 0
        if not bool(miss.any()):
            return rows
        idx = miss.nonzero().squeeze(-1)
        probe = None if stops is None else (rows.index_select(0, idx), stops.index_select(0, idx), version)
        add = self.index.add if probe is None else (lambda d: self.index.add(d, probe))
        return rows.index_copy(0, idx, add(digits.index_select(0, idx)))

    def update(self, transition: TensorDictBase) -> None:
        nxt = transition.get("next")
        rows = self._add_rows(transition)
        self._grow(len(self.index))
        target = nxt.get("reward").reshape(-1).to(self.q.dtype)
        if self.gamma > 0:
            next_digits = self.digits(nxt)
            next_rows, stops, version = self._probe(next_digits)
            self._last = (self.index, next_digits, next_rows, stops, version)
            q_next = self.q_values(next_rows).amax(-1)
            alive = ~nxt.get("terminated").reshape(-1)
            target = target + self.gamma * q_next * alive
        flat = rows * self.n_actions + transition.get("action").reshape(-1).long()
        q_flat = self.q.view(-1)
        cells, inverse = torch.unique(flat, return_inverse=True)
        err = torch.zeros(cells.numel(), dtype=self.q.dtype, device=self.device)
        err.index_add_(0, inverse, target - q_flat.index_select(0, flat))
        count = torch.bincount(inverse, minlength=cells.numel()).to(self.q.dtype)
        # the cells are distinct, so this adds to each entry once: q + α err / count
        q_flat.index_add_(0, cells, self.alpha * err / count)
        self.updates += 1

    def _grow(self, n: int) -> None:
        if n > self.q.shape[0]:
            cap = max(n, 2 * self.q.shape[0])
            q = self._new_table(cap, self.q.dtype)
            q[: self.q.shape[0]] = self.q
            self.q = q

    @property
    def table_size(self) -> int:
        return len(self.index)

    def table_bytes(self) -> int:
        return self.table_size * self.n_actions * self.q.element_size() + self.index.nbytes()

    def metrics(self) -> dict[str, float]:
        return {
            "alpha": self.alpha,
            "epsilon": self.eps,
            "table_keys": self.table_size,
            "table_bytes": self.table_bytes(),
        }

    def state_dict(self) -> dict:
        return {
            "q": self.q[: self.table_size].clone(),
            "index": self.index.state_dict(),
            "rng": self.rng.get_state(),
            "episodes": self.episodes,
            "updates": self.updates,
        }

    def policy_state(self) -> dict:
        """The table and its key index (a copy): what the greedy policy reads."""
        return {"q": self.q[: self.table_size].clone(), "index": copy.deepcopy(self.index.state_dict())}

    def load_policy_state(self, state: dict) -> None:
        self.index.load_state_dict(copy.deepcopy(state["index"]))
        self._last = None
        q = state["q"].to(self.device)
        self.q = self._new_table(max(1024, q.shape[0]), q.dtype)
        self.q[: q.shape[0]] = q

    def load_state_dict(self, state: dict) -> None:
        self.index.load_state_dict(state["index"])
        self._last = None
        q = state["q"].to(self.device)
        self.q = self._new_table(max(1024, q.shape[0]), q.dtype)
        self.q[: q.shape[0]] = q
        self.rng.set_state(state["rng"])
        self.set_progress(int(state["episodes"]))
        self.updates = int(state.get("updates", 0))

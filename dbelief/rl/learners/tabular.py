"""Tabular Q-learning on quantized beliefs, the paper's learner (Section IV, SPEC §7),
vectorized over the batch of envs."""

from __future__ import annotations

import math

import torch
from tensordict import TensorDictBase

from dbelief.rl.learners.base import EpsilonSchedule, Learner, greedy
from dbelief.rl.qtable import DigitKeyTable
from dbelief.rl.transforms import belief_key

__all__ = ["SortedVocab", "BeliefKeyIndex", "TabularQLearner"]

_ID_BITS = 31  # ids of one vocabulary stay below 2^31, so two of them pack into one int64


def _merge_sorted(keys, ids, new_keys, new_ids):
    """Merge sorted ``new_keys`` (absent from ``keys``) into sorted ``keys``, in one pass."""
    n, k = keys.numel(), new_keys.numel()
    pos = torch.searchsorted(keys, new_keys) + torch.arange(k, device=keys.device)
    is_new = torch.zeros(n + k, dtype=torch.bool, device=keys.device)
    is_new[pos] = True
    out_keys = torch.empty(n + k, dtype=keys.dtype, device=keys.device)
    out_keys[pos], out_keys[~is_new] = new_keys, keys
    out_ids = torch.empty_like(out_keys)
    out_ids[pos], out_ids[~is_new] = new_ids, ids
    return out_keys, out_ids


def _search(keys, ids, q):
    n = keys.numel()
    if n == 0:
        return torch.full_like(q, -1)
    pos = torch.searchsorted(keys, q).clamp_max(n - 1)
    return torch.where(keys[pos] == q, ids[pos], torch.full_like(q, -1))


class SortedVocab:
    """A growing set of int64 keys with dense ids (in order of arrival), found by binary search.

    Keys live in two sorted arrays: a large ``main`` one and a small ``recent`` one that new keys
    are merged into. ``recent`` is folded into ``main`` once it holds a quarter as many keys, so
    each insertion costs O(1) amortized instead of a pass over the whole table every step.
    """

    def __init__(self, device=None):
        empty = lambda: torch.empty(0, dtype=torch.long, device=device)  # noqa: E731
        self.keys, self.ids = empty(), empty()
        self.recent_keys, self.recent_ids = empty(), empty()

    def __len__(self) -> int:
        return self.keys.numel() + self.recent_keys.numel()

    def lookup(self, q: torch.Tensor) -> torch.Tensor:
        """Ids of ``q``'s keys, -1 where unseen."""
        ids = _search(self.keys, self.ids, q)
        if self.recent_keys.numel():
            ids = torch.where(ids >= 0, ids, _search(self.recent_keys, self.recent_ids, q))
        return ids

    def add(self, q: torch.Tensor) -> torch.Tensor:
        """Ids of ``q``'s keys, giving new keys the next free ids."""
        ids = self.lookup(q)
        miss = ids < 0
        if not bool(miss.any()):
            return ids
        new, inverse = torch.unique(q[miss], return_inverse=True)
        n = len(self)
        if n + new.numel() >= 2**_ID_BITS:
            raise RuntimeError(f"vocabulary is full ({n + new.numel()} keys)")
        new_ids = torch.arange(n, n + new.numel(), device=q.device)
        self.recent_keys, self.recent_ids = _merge_sorted(
            self.recent_keys, self.recent_ids, new, new_ids
        )
        if self.recent_keys.numel() * 4 > max(self.keys.numel(), 4096):
            self.keys, self.ids = _merge_sorted(self.keys, self.ids, self.recent_keys, self.recent_ids)
            self.recent_keys, self.recent_ids = self.recent_keys[:0], self.recent_ids[:0]
        ids = ids.clone()
        ids[miss] = new_ids[inverse]
        return ids

    def nbytes(self) -> int:
        return len(self) * 16

    def state_dict(self) -> dict:
        keys, ids = _merge_sorted(self.keys, self.ids, self.recent_keys, self.recent_ids)
        return {"keys": keys, "ids": ids}

    def load_state_dict(self, state: dict) -> None:
        device = self.keys.device  # checkpoints are loaded onto the CPU
        self.keys, self.ids = state["keys"].to(device), state["ids"].to(device)
        self.recent_keys, self.recent_ids = self.keys[:0], self.ids[:0]


class BeliefKeyIndex:
    """Exact map from a quantized state key (a row of base-``base`` digits) to a dense row id.

    The digits are packed into int64 words (as many digits as fit in 62 bits); each word gets a
    dense id from its own :class:`SortedVocab`, and the ids are folded pairwise into one id, so
    the key is exact for any map size (no hashing, no collisions).
    """

    def __init__(self, n_digits: int, base: int, device=None):
        self.base = base
        per_word = max(1, int(62 // math.log2(base)))
        self.splits = [min(per_word, n_digits - s) for s in range(0, n_digits, per_word)]
        self.powers = [base ** torch.arange(k, device=device) for k in self.splits]
        self.words = [SortedVocab(device) for _ in self.splits]
        self.folds = [SortedVocab(device) for _ in self.splits[1:]]

    def _ids(self, digits: torch.Tensor, add: bool) -> torch.Tensor:
        chunks = torch.split(digits, self.splits, dim=-1)
        word_ids = []
        for chunk, powers, vocab in zip(chunks, self.powers, self.words):
            w = (chunk * powers).sum(-1)
            word_ids.append(vocab.add(w) if add else vocab.lookup(w))
        row = word_ids[0]
        for wid, vocab in zip(word_ids[1:], self.folds):
            missing = (row < 0) | (wid < 0)
            packed = torch.where(missing, torch.full_like(row, -1), (row << _ID_BITS) | wid)
            row = vocab.add(packed) if add else vocab.lookup(packed)
            row = torch.where(missing, torch.full_like(row, -1), row)
        return row

    def lookup(self, digits: torch.Tensor) -> torch.Tensor:
        return self._ids(digits, add=False)

    def add(self, digits: torch.Tensor) -> torch.Tensor:
        return self._ids(digits, add=True)

    def __len__(self) -> int:
        return len(self.folds[-1]) if self.folds else len(self.words[0])

    def nbytes(self) -> int:
        return sum(v.nbytes() for v in self.words + self.folds)

    def state_dict(self) -> dict:
        return {"words": [v.state_dict() for v in self.words],
                "folds": [v.state_dict() for v in self.folds]}

    def load_state_dict(self, state: dict) -> None:
        for v, s in zip(self.words, state["words"]):
            v.load_state_dict(s)
        for v, s in zip(self.folds, state["folds"]):
            v.load_state_dict(s)


class TabularQLearner(Learner):
    """Q-learning over the quantized belief key (SPEC §7).

    The key is each belief probability of ``x, y, l`` quantized as ``floor(levels · b + 0.5)``,
    with the heading and the holding flag. Unseen keys have Q = 0. The table grows as keys
    appear. α decays by ``alpha_decay`` every ``alpha_decay_every`` training episodes; ε is
    linear (:class:`~dbelief.rl.learners.base.EpsilonSchedule`). A truncated episode bootstraps
    from its last observation, a terminated one does not.

    Batched update: where several envs update the same ``(key, action)`` in one step, the
    entry moves by α times their mean TD error (one update toward the mean target), so a batch
    never overshoots the way a sum of B updates would.

    Args:
        sizes: number of values of each attribute, e.g. ``{"x": 13, "y": 13, "l": 4}``.
        n_actions: size of the action space.
        total_episodes: training episodes, for the ε schedule.
        alpha, alpha_decay, alpha_decay_every, gamma, epsilon_start, epsilon_end,
            epsilon_fraction, levels: see ``conf/learner/tabular.yaml``.
        seed: seed of the learner's generator (exploration and tie-breaking).
        device: torch device of the table.
    """

    name = "tabular"

    def __init__(
        self,
        sizes: dict[str, int],
        n_actions: int = 4,
        total_episodes: int = 20000,
        alpha: float = 0.1,
        alpha_decay: float = 0.9,
        alpha_decay_every: int = 500,
        gamma: float = 1.0,
        epsilon_start: float = 1.0,
        epsilon_end: float = 0.05,
        epsilon_fraction: float = 0.5,
        levels: int = 10,
        seed: int = 0,
        device=None,
    ):
        if not 0 < float(alpha) <= 1:
            raise ValueError(f"alpha must be in (0, 1], got {alpha!r}")
        if not 0 < float(alpha_decay) <= 1:
            raise ValueError(f"alpha_decay must be in (0, 1], got {alpha_decay!r}")
        if not (isinstance(alpha_decay_every, int) and alpha_decay_every >= 1):
            raise ValueError(f"alpha_decay_every must be an integer >= 1, got {alpha_decay_every!r}")
        if not 0 <= float(gamma) <= 1:
            raise ValueError(f"gamma must be in [0, 1], got {gamma!r}")
        if not (isinstance(levels, int) and levels >= 1):
            raise ValueError(f"levels must be an integer >= 1, got {levels!r}")
        self.attributes = tuple(sizes)
        self.n_actions = n_actions
        self.alpha0, self.alpha_decay, self.alpha_every = float(alpha), float(alpha_decay), alpha_decay_every
        self.gamma = float(gamma)
        self.levels = levels
        self.epsilon = EpsilonSchedule(epsilon_start, epsilon_end, epsilon_fraction, total_episodes)
        self.device = torch.device(device or "cpu")
        n_digits = sum(sizes.values()) + 2  # + heading + holding
        self.index = DigitKeyTable(n_digits, base=max(levels + 1, 4), device=self.device)
        self.q = torch.zeros(1024, n_actions, device=self.device)
        self.rng = torch.Generator(device=self.device)
        self.rng.manual_seed(int(seed))
        self.episodes = 0
        self._cache = None
        self._next_cache = None

    # ------------------------------------------------------------------ schedules
    @property
    def alpha(self) -> float:
        return self.alpha0 * self.alpha_decay ** (self.episodes // self.alpha_every)

    @property
    def eps(self) -> float:
        return self.epsilon(self.episodes)

    def set_progress(self, episodes: int) -> None:
        self.episodes = int(episodes)

    # ------------------------------------------------------------------ keys
    def digits(self, td: TensorDictBase) -> torch.Tensor:
        """The quantized key ``(B, sum(M) + 2)`` int64 (SPEC §7)."""
        q = [torch.floor(td.get(belief_key(a)) * self.levels + 0.5).long() for a in self.attributes]
        return torch.cat(
            [*q, td.get("heading").long().unsqueeze(-1), td.get("holding").long().unsqueeze(-1)],
            dim=-1,
        ).clamp_(0, self.levels)

    def q_values(self, rows: torch.Tensor) -> torch.Tensor:
        seen = rows >= 0
        return torch.where(seen.unsqueeze(-1), self.q[rows.clamp_min(0)], torch.zeros((), device=self.device))

    # ------------------------------------------------------------------ Learner
    def _rows(self, digits: torch.Tensor) -> torch.Tensor:
        """Row ids of ``digits`` (-1 where unseen), reusing the next-state rows that the last
        :meth:`update` looked up: after ``step_and_maybe_reset`` every env that was not reset
        has exactly that key. Keys are never removed and ids never change, so a found row
        stays valid; only rows whose key differs (reset envs) or was unseen are looked up."""
        cached = self._next_cache
        if cached is None or cached[0] is not self.index or cached[1].shape != digits.shape:
            return self.index.lookup(digits)
        _, prev, rows = cached
        redo = (rows < 0) | (prev != digits).any(-1)
        if bool(redo.any()):
            idx = redo.nonzero().squeeze(-1)
            rows = rows.clone()
            rows[idx] = self.index.lookup(digits[idx])
        return rows

    def act(self, td: TensorDictBase, explore: bool) -> torch.Tensor:
        digits = self.digits(td)
        rows = self._rows(digits)
        # step_and_maybe_reset returns the tensordict that act() saw, with "next" added, so
        # update() reuses its key and rows rather than quantizing and looking up twice.
        self._cache = (td, self.index, digits, rows)
        q = self.q_values(rows)
        action = greedy(q, self.rng)
        if explore:
            B = action.shape[0]
            rand = torch.randint(self.n_actions, (B,), generator=self.rng, device=self.device)
            coin = torch.rand(B, generator=self.rng, device=self.device) < self.eps
            action = torch.where(coin, rand, action)
        return action

    def _add_rows(self, transition: TensorDictBase) -> torch.Tensor:
        """Row ids of the transition's keys, adding the unseen ones (as ``index.add`` would,
        with the same ids: only keys act() did not find are passed on)."""
        cached, self._cache = self._cache, None
        if cached is None or cached[0] is not transition or cached[1] is not self.index:
            return self.index.add(self.digits(transition))
        _, _, digits, rows = cached
        miss = rows < 0
        if bool(miss.any()):
            idx = miss.nonzero().squeeze(-1)
            rows = rows.clone()
            rows[idx] = self.index.add(digits[idx])
        return rows

    def update(self, transition: TensorDictBase) -> None:
        nxt = transition.get("next")
        rows = self._add_rows(transition)
        self._next_cache = None
        self._grow(len(self.index))
        target = nxt.get("reward").reshape(-1).to(self.q.dtype)
        if self.gamma > 0:
            next_digits = self.digits(nxt)
            next_rows = self.index.lookup(next_digits)
            self._next_cache = (self.index, next_digits, next_rows)
            q_next = self.q_values(next_rows).max(-1).values
            alive = ~nxt.get("terminated").reshape(-1)
            target = target + self.gamma * q_next * alive
        flat = rows * self.n_actions + transition.get("action").reshape(-1).long()
        q_flat = self.q.view(-1)
        cells, inverse = torch.unique(flat, return_inverse=True)
        err = torch.zeros(cells.numel(), dtype=self.q.dtype, device=self.device)
        err.index_add_(0, inverse, target - q_flat[flat])
        count = torch.bincount(inverse, minlength=cells.numel()).to(self.q.dtype)
        q_flat[cells] += self.alpha * err / count
        self.updates += 1

    def _grow(self, n: int) -> None:
        if n > self.q.shape[0]:
            cap = max(n, 2 * self.q.shape[0])
            q = torch.zeros(cap, self.n_actions, dtype=self.q.dtype, device=self.device)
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

    def load_state_dict(self, state: dict) -> None:
        self.index.load_state_dict(state["index"])
        self._cache = self._next_cache = None
        q = state["q"].to(self.device)
        self.q = torch.zeros(max(1024, q.shape[0]), self.n_actions, dtype=q.dtype, device=self.device)
        self.q[: q.shape[0]] = q
        self.rng.set_state(state["rng"])
        self.episodes = int(state["episodes"])
        self.updates = int(state.get("updates", 0))

"""An exact, vectorized hash table from fixed-width integer keys to dense row ids: the key
index of the tabular learner's Q-table (model §7).

A key is ``n_words`` int64 words (any bit pattern). The table is open addressing with linear
probing in plain torch tensors: ``slot_keys (capacity, n_words)`` holds the keys where they
landed and ``slot_ids (capacity,)`` their row ids (-1 = empty slot). Every stored key is
compared word for word, so the table is exact: the hash only picks where a key's probe starts.
A whole batch is looked up, or inserted, in a few tensor ops per probe round, and the rounds end
when every key has found itself or an empty slot (a handful of rounds at load ≤ 1/2).

:class:`DigitKeyTable` packs a row of base-``base`` digits (the quantized belief key) into such
words exactly, and offers the ``lookup``/``add`` interface the tabular learner uses. Torch only.
"""

from __future__ import annotations

import torch

__all__ = ["KeyTable", "DigitKeyTable", "pack_digits"]

_LOW32 = 0xFFFFFFFF
# Slots read per lookup round after the first, shared among the keys still probing: a few
# keys read long runs (one round settles them), many keys short ones (less wasted reading).
_RUN_SLOTS = 4096


def _multipliers(k: int) -> list[int]:
    """``k`` fixed odd multipliers below 2^29 (the top bits of a Weyl sequence): a 32-bit half
    of a word times one stays below 2^61 in magnitude, so the hash never overflows int64
    (torch's integer multiply has no defined wrap-around to rely on)."""
    return [(((i + 1) * 0x9E3779B97F4A7C15) % 2**64) >> 35 | 1 for i in range(k)]


def _int64_rows(t, width: int, name: str) -> torch.Tensor:
    """``t`` if it is an int64 tensor ``(B, width)``; else a TypeError/ValueError naming it."""
    if not isinstance(t, torch.Tensor) or t.dtype != torch.long:
        raise TypeError(f"{name} must be an int64 tensor, got {getattr(t, 'dtype', type(t))}")
    if t.dim() != 2 or t.shape[1] != width:
        raise ValueError(f"{name} must have shape (B, {width}), got {tuple(t.shape)}")
    return t


def pack_digits(digits: torch.Tensor, bits: int, n_words: int) -> torch.Tensor:
    """Pack digits ``(B, D)`` int64, each in ``[0, 2^bits)``, into words ``(B, n_words)`` int64.

    Digit ``i`` occupies bits ``bits·(i mod k) ...`` of word ``i // k`` with ``k = 64 // bits``
    digits per word (the top field may set the sign bit: the words are bit patterns). The map is
    injective on such digits; digits outside the range alias and are the caller's to prevent.
    """
    per_word = 64 // bits
    B, D = digits.shape
    pad = n_words * per_word - D
    if pad < 0:
        raise ValueError(f"{D} digits of {bits} bits do not fit in {n_words} int64 words")
    if pad:
        digits = torch.cat([digits, digits.new_zeros(B, pad)], dim=-1)
    shifts = torch.arange(0, per_word * bits, bits, device=digits.device)
    # The fields are disjoint, so their sum is their bitwise OR (no carries).
    return (digits.reshape(B, n_words, per_word) << shifts).sum(-1)


class KeyTable:
    """Exact map from keys ``(B, n_words)`` int64 to dense row ids ``0, 1, 2, ...``.

    Ids are given in order of first insertion: within one :meth:`insert` batch, new keys get
    their ids in the order of their first occurrence in the batch, so the table assigns ids
    exactly as a Python dict filled by iterating over the batches would. Ids never change.
    The table doubles its capacity before an insertion could push the load past ``max_load``.

    Args:
        n_words: int64 words per key.
        capacity: initial number of slots (rounded up to a power of two, at least 2).
        max_load: largest fraction of occupied slots, in ``(0, 0.9]``.
        device: torch device of the table.
    """

    def __init__(self, n_words: int, capacity: int = 1024, max_load: float = 0.5, device=None):
        if not (isinstance(n_words, int) and n_words >= 1):
            raise ValueError(f"n_words must be an integer >= 1, got {n_words!r}")
        if not (isinstance(capacity, int) and capacity >= 1):
            raise ValueError(f"capacity must be an integer >= 1, got {capacity!r}")
        if not 0 < float(max_load) <= 0.9:
            raise ValueError(f"max_load must be in (0, 0.9], got {max_load!r}")
        self.n_words, self.max_load = n_words, float(max_load)
        self.device = torch.device(device or "cpu")
        mult = torch.tensor(_multipliers(2 * n_words), device=self.device)
        self._mult_lo, self._mult_hi = mult[:n_words], mult[n_words:]
        self.n = 0
        #: Counts the changes of the table's slots (an insertion of new keys, a rebuild): a
        #: :meth:`probe` answer holds while the version is the one it was made at.
        self.version = 0
        self._allocate(max(2, 1 << (capacity - 1).bit_length()))

    def _allocate(self, capacity: int) -> None:
        self.version += 1
        self.capacity, self.mask = capacity, capacity - 1
        self.slot_ids = torch.full((capacity,), -1, dtype=torch.long, device=self.device)
        self.slot_keys = torch.zeros(capacity, self.n_words, dtype=torch.long, device=self.device)

    def __len__(self) -> int:
        return self.n

    def nbytes(self) -> int:
        """Bytes held by the table's tensors (all slots, used or not)."""
        return self.slot_ids.nbytes + self.slot_keys.nbytes

    def home(self, words: torch.Tensor) -> torch.Tensor:
        """First probe slot of each key ``(B,)``: a multiply-xor hash of the words' 32-bit
        halves, its high product bits folded onto the low ones that the mask keeps."""
        p = (words & _LOW32) * self._mult_lo + (words >> 32) * self._mult_hi  # |p| < 2^62
        h = p[:, 0]
        for j in range(1, self.n_words):
            h = h ^ p[:, j]
        return (h ^ (h >> 29)) & self.mask

    # ------------------------------------------------------------------ lookup
    def _gather(self, s: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Ids ``s.shape`` and keys ``(*s.shape, n_words)`` at slots ``s`` (``index_select``
        on the flat slots: several times faster on the CPU than advanced indexing)."""
        flat = s.reshape(-1)
        return (self.slot_ids.index_select(0, flat).view(s.shape),
                self.slot_keys.index_select(0, flat).view(*s.shape, self.n_words))

    def _same(self, k: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
        """Whether keys ``k (..., n_words)`` equal ``w`` (broadcast), word by word (a reduction
        over the short last dim is several times slower)."""
        eq = k[..., 0] == w[..., 0]
        for j in range(1, self.n_words):
            eq &= k[..., j] == w[..., j]
        return eq

    def _find(self, words: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Ids ``(B,)`` (-1 where absent) and the slot where each key's probe stopped: its own
        slot, or for an absent key the empty slot where an insertion of it can start.

        Round 1 reads each key's home slot, which settles most keys (4 in 5 at load 0.4);
        each later round reads the next run of slots of the keys left, at least twice as long
        as the last run and about ``_RUN_SLOTS`` slots in all."""
        end = self.home(words)
        # A probe stops at its key or at an empty slot; either way the slot's id is the
        # answer (-1 for empty).
        ids, k = self._gather(end)
        stop = self._same(k, words) | (ids < 0)
        todo = (~stop).nonzero().squeeze(-1)
        if todo.numel() == 0:
            return ids, end
        last, w, width = end.index_select(0, todo), words.index_select(0, todo), 1
        while True:
            width = min(max(2 * width, _RUN_SLOTS // todo.numel()), self.capacity)
            s = (last.unsqueeze(-1) + torch.arange(1, width + 1, device=self.device)) & self.mask
            v, k = self._gather(s)  # (A, width), (A, width, n_words)
            stop = self._same(k, w.unsqueeze(1)) | (v < 0)
            first = stop.to(torch.uint8).max(-1, keepdim=True).indices  # the first stop in the run
            ids.index_copy_(0, todo, v.gather(1, first).squeeze(1))
            end.index_copy_(0, todo, s.gather(1, first).squeeze(1))
            more = (~stop.any(-1)).nonzero().squeeze(-1)
            if more.numel() == 0:
                return ids, end
            todo, w = todo.index_select(0, more), w.index_select(0, more)
            last = s[:, -1].index_select(0, more)

    def find(self, words: torch.Tensor) -> torch.Tensor:
        """Row ids ``(B,)`` of the keys ``(B, n_words)``, -1 for keys not in the table."""
        return self.probe(words)[0]

    def probe(self, words: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, int]:
        """:meth:`find` with what an insertion of the absent keys needs: ``(ids, stops,
        version)``, ``stops`` ``(B,)`` the slot where each key's probe stopped. Passed to
        :meth:`insert` (of some of these keys, in any order) while the table is still at
        ``version``, it spares that insertion the search."""
        ids, stops = self._find(_int64_rows(words, self.n_words, "keys"))
        return ids, stops, self.version

    # ------------------------------------------------------------------ insertion
    def _place(self, words: torch.Tensor, tags: torch.Tensor, s: torch.Tensor,
               dedup: bool) -> torch.Tensor:
        """Probe from slots ``s`` until each key ``words (K, n_words)``, absent from the
        table, owns a slot or, with ``dedup``, meets an equal key placed in this call. An
        empty slot wanted by several keys goes to the largest of their distinct ``tags``,
        deterministically, and takes that tag and key at once, so the others compare against
        it and move on. Returns the slot of each key ``(K,)``."""
        out = torch.empty_like(s)
        todo = torch.arange(words.shape[0], device=self.device)
        t, w = tags, words
        while True:
            free = (self.slot_ids.index_select(0, s) == -1).nonzero().squeeze(-1)
            if free.numel():
                fs, ft = s.index_select(0, free), t.index_select(0, free)
                self.slot_ids.scatter_reduce_(0, fs, ft, "amax", include_self=False)
                won = (self.slot_ids.index_select(0, fs) == ft).nonzero().squeeze(-1)
                self.slot_keys.index_copy_(0, fs.index_select(0, won),
                                           w.index_select(0, free.index_select(0, won)))
            v, k = self._gather(s)
            # a tag <= -2 marks a slot claimed in this call (see insert)
            done = (v <= -2) & self._same(k, w) if dedup else v == t
            out.index_copy_(0, todo, s)
            keep = (~done).nonzero().squeeze(-1)
            if keep.numel() == 0:
                return out
            todo, t = todo.index_select(0, keep), t.index_select(0, keep)
            w = w.index_select(0, keep)
            s = (s.index_select(0, keep) + 1) & self.mask

    def insert(self, words: torch.Tensor, probe: tuple | None = None) -> torch.Tensor:
        """Row ids ``(B,)`` of the keys ``(B, n_words)``, inserting the absent ones first.

        New keys get ids ``len(self), len(self) + 1, ...`` in the order of their first
        occurrence in ``words``; repeated keys in the batch share one id. ``probe``: the
        ``(ids, stops, version)`` of these very keys from :meth:`probe` (rows picked from its
        answer); used only while the table is at that version, where it is the search's
        own answer, else the keys are searched again."""
        words = _int64_rows(words, self.n_words, "keys")
        if probe is not None and probe[2] == self.version:
            ids, end = probe[0].clone(), probe[1]
        else:
            ids, end = self._find(words)
        miss = (ids < 0).nonzero().squeeze(-1)
        if miss.numel() == 0:
            return ids
        new = words.index_select(0, miss)
        if self.n + miss.numel() > self.max_load * self.capacity:  # (counting repeats)
            self._grow(self.n + miss.numel())
            start = self.home(new)
        else:
            start = end.index_select(0, miss)
        # A slot claimed in this call holds the tag -2 - (position in the batch) until the
        # ids are dealt: the largest tag among a key's copies is its first occurrence, which
        # claims the slot for all of them (they travel together: same key, same probe).
        tags = -2 - miss
        slots = self._place(new, tags, start, dedup=True)
        # the slot of each new key, in batch order
        first = slots[self.slot_ids.index_select(0, slots) == tags]
        k = first.numel()
        self.slot_ids.index_copy_(0, first, torch.arange(self.n, self.n + k, device=self.device))
        self.n += k
        self.version += 1
        return ids.index_copy_(0, miss, self.slot_ids.index_select(0, slots))

    def _grow(self, n: int) -> None:
        capacity = self.capacity
        while n > self.max_load * capacity:
            capacity *= 2
        self._rebuild(self.keys(), capacity)

    def _rebuild(self, keys: torch.Tensor, capacity: int) -> None:
        """Fill a fresh table of ``capacity`` slots with the distinct ``keys (N, n_words)``,
        row ``i`` of which has id ``i``, in one pass: with the keys sorted by home slot, linear
        probing puts the ``i``-th at ``i + max_{j <= i} (home_j - j)`` (each takes its home or
        the slot after the previous one). Only the keys pushed past the table's end are
        placed by probing, from slot 0 on."""
        self._allocate(capacity)
        self.n = keys.shape[0]
        home = self.home(keys)
        order = torch.argsort(home, stable=True)
        rank = torch.arange(self.n, device=self.device)
        pos = rank + torch.cummax(home[order] - rank, 0).values
        fits = pos < capacity
        self.slot_ids[pos[fits]] = order[fits]
        self.slot_keys[pos[fits]] = keys[order[fits]]
        over = order[~fits]
        if over.numel():
            self._place(keys[over], over, torch.zeros_like(over), dedup=False)

    # ------------------------------------------------------------------ state
    def keys(self) -> torch.Tensor:
        """The stored keys ``(len(self), n_words)`` int64, row ``i`` being the key of id ``i``."""
        used = (self.slot_ids >= 0).nonzero().squeeze(-1)
        out = torch.empty(self.n, self.n_words, dtype=torch.long, device=self.device)
        out[self.slot_ids[used]] = self.slot_keys[used]
        return out

    def state_dict(self) -> dict:
        """``{"keys": (N, n_words) int64}``, in id order: all a checkpoint needs."""
        return {"keys": self.keys()}

    def load_state_dict(self, state: dict) -> None:
        """Restore what :meth:`state_dict` returned (onto this table's device)."""
        keys = state.get("keys") if isinstance(state, dict) else None
        if not isinstance(keys, torch.Tensor) or keys.dtype != torch.long or keys.dim() != 2 \
                or keys.shape[1] != self.n_words:
            found = sorted(state) if isinstance(state, dict) else type(state).__name__
            raise ValueError(f"state must be {{'keys': int64 tensor (N, {self.n_words})}}, got "
                             f"{found} with keys {getattr(keys, 'dtype', None)} "
                             f"{tuple(getattr(keys, 'shape', ()))}")
        keys = keys.to(self.device)
        capacity = self.capacity
        while keys.shape[0] > self.max_load * capacity:
            capacity *= 2
        self._rebuild(keys, capacity)
        if self.n and self.find(keys).ne(torch.arange(self.n, device=self.device)).any():
            raise ValueError("state['keys'] holds repeated keys")


class DigitKeyTable(KeyTable):
    """A :class:`KeyTable` keyed by rows of ``n_digits`` base-``base`` digits, packed exactly
    into int64 words (:func:`pack_digits`; 32 digits of base 11 fill two words).

    The tabular learner's quantized belief key (model §7: 30 digits ``floor(10 b + 0.5)`` of
    ``x, y, l`` with heading and holding) is such a row; :meth:`lookup` and :meth:`add` take
    it as ``(B, n_digits)`` int64 with every digit in ``[0, base)``.
    """

    def __init__(self, n_digits: int, base: int, **kwargs):
        if not (isinstance(n_digits, int) and n_digits >= 1):
            raise ValueError(f"n_digits must be an integer >= 1, got {n_digits!r}")
        if not (isinstance(base, int) and base >= 2):
            raise ValueError(f"base must be an integer >= 2, got {base!r}")
        self.n_digits, self.base = n_digits, base
        self.bits = (base - 1).bit_length()
        per_word = 64 // self.bits
        super().__init__(-(-n_digits // per_word), **kwargs)

    def pack(self, digits: torch.Tensor) -> torch.Tensor:
        """Words ``(B, n_words)`` of digit rows ``(B, n_digits)``."""
        return pack_digits(_int64_rows(digits, self.n_digits, "digits"), self.bits, self.n_words)

    def lookup(self, digits: torch.Tensor) -> torch.Tensor:
        """Row ids ``(B,)`` of the digit rows, -1 where unseen."""
        return self._find(self.pack(digits))[0]

    def probe_digits(self, digits: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, int]:
        """:meth:`lookup` as :meth:`KeyTable.probe` answers it: ``(ids, stops, version)``."""
        return self.probe(self.pack(digits))

    def add(self, digits: torch.Tensor, probe: tuple | None = None) -> torch.Tensor:
        """Row ids ``(B,)`` of the digit rows, giving unseen ones the next ids (first
        occurrence first); ``probe`` as for :meth:`KeyTable.insert`, from
        :meth:`probe_digits` of these rows."""
        return self.insert(self.pack(digits), probe)

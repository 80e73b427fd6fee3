"""A replay buffer in a checkpoint: its transitions at their filled length, each entry packed
losslessly, and its writer's position — so that a resumed run is the same run, and a DQN or
DRQN checkpoint holds what the buffer holds, not its preallocated capacity.

Through the buffer's public API only: ``rb[:n]`` to read, ``extend`` to refill a new buffer in
the same storage order, ``rb.writer.state_dict()`` / ``load_state_dict`` for where the next
transitions go once it has wrapped.
"""

from __future__ import annotations

import zlib
from collections.abc import Sequence

import torch
from tensordict import NestedKey, TensorDict
from torchrl.data import ReplayBuffer

__all__ = ["buffer_state", "load_buffer_state", "pack", "unpack"]


def buffer_state(rb: ReplayBuffer, keep: bool = True) -> dict:
    """``rb``'s transitions in storage order at its filled length and its writer's position;
    ``keep=False``: the position alone (``checkpoint.replay=false``).

    Each entry (a dotted key: ``"next.belief_x"``) is zlib-packed (:func:`pack`): lossless,
    and small where the beliefs are mostly exact zeros (fetch's full 200,000-transition DQN
    buffer: 54 MB of tensors, 9.9 MB packed, in 0.5 s)."""
    n = len(rb)
    data = None
    if keep and n:
        flat = rb[:n].exclude("index").flatten_keys(".")
        data = {k: pack(v) for k, v in flat.items()}
    return {"transitions": data, "writer": rb.writer.state_dict()}


def load_buffer_state(rb: ReplayBuffer, state: dict, keys: Sequence[NestedKey]) -> ReplayBuffer:
    """Fill the new, empty ``rb`` with what :func:`buffer_state` saved and return it, after
    checking it: every one of ``keys`` present (a nested key may be a sub-tensordict's
    prefix), one length for all entries, no more than ``rb`` holds. A ``ValueError`` in one
    line otherwise, before ``rb`` is touched."""
    try:
        packed, writer = state["transitions"], state["writer"]
        data = None if packed is None else {k: unpack(v) for k, v in packed.items()}
    except (KeyError, TypeError, ValueError, AttributeError, RuntimeError, zlib.error):
        raise ValueError("checkpoint replay buffer is not a replay learner's (or it is damaged)") from None
    if data is None:  # left out of the checkpoint: the run refills it
        return rb
    wanted = {".".join(k) if isinstance(k, tuple) else k for k in keys}
    missing = {k for k in wanted if k not in data and not any(n.startswith(k + ".") for n in data)}
    if missing:
        raise ValueError(f"checkpoint replay buffer lacks {sorted(missing)}")
    lengths = {len(v) for v in data.values()}
    if len(lengths) != 1:
        raise ValueError("checkpoint replay buffer is inconsistent (entries of different lengths)")
    n, capacity = lengths.pop(), rb.storage.max_size
    if n > capacity:
        raise ValueError(f"checkpoint replay buffer holds {n} transitions, more than this "
                         f"learner's buffer_size {capacity}")
    rb.extend(TensorDict(data, batch_size=[n]).unflatten_keys(".").to(rb.storage.device))
    rb.writer.load_state_dict(writer)
    return rb


def pack(t: torch.Tensor) -> dict:
    """``t`` as ``{"zlib": uint8 bytes, "dtype", "shape"}``: tensors, strings and lists only,
    which ``torch.load(weights_only=True)`` reads."""
    a = t.detach().to("cpu").contiguous()
    raw = a.reshape(-1).view(torch.uint8).numpy().tobytes()
    return {"zlib": torch.frombuffer(bytearray(zlib.compress(raw, 1)), dtype=torch.uint8),
            "dtype": str(a.dtype).removeprefix("torch."), "shape": list(a.shape)}


def unpack(p: dict) -> torch.Tensor:
    """The tensor that :func:`pack` packed."""
    dtype = getattr(torch, p["dtype"])
    if not isinstance(dtype, torch.dtype):
        raise ValueError(f"not a dtype: {p['dtype']!r}")
    raw = bytearray(zlib.decompress(p["zlib"].numpy().tobytes()))
    return torch.frombuffer(raw, dtype=torch.uint8).view(dtype).reshape(p["shape"])

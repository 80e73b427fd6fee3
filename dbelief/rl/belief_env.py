"""The transformed env that :func:`~dbelief.rl.builders.make_env` returns: the domain's env under
a ``BeliefTransform``, with TorchRL's auto-reset done on the reset envs' rows only.

TorchRL's ``step_and_maybe_reset`` resets the envs that are done through ``maybe_reset`` →
``reset``, which builds a reset tensordict of the whole batch and merges it into the running
one with ``torch.where`` over every entry. At ``B = 4096`` with a few dozen envs done per step
that is a memory pass over every ``(B, ...)`` entry for a handful of rows. :class:`BeliefEnv`
overrides the public ``maybe_reset`` alone: where the base env can reset given rows
(``reset_envs(idx)``, as :class:`~dbelief.domains.fetch.env.FetchEnv` can) it resets only the
done envs, computes their reset beliefs (model §3) and copies those rows in. Everything else is
TorchRL's ``TransformedEnv``. This is the one fast path of the env (docs/bench.md gives what it
buys); a plain ``TransformedEnv(base, transform)`` gives the same rollouts (a test compares the
two entry for entry over whole rollouts), and ``make_env(..., fast_reset=False)`` builds that.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.envs import Compose, TransformedEnv

from dbelief.rl.transforms import BeliefTransform

__all__ = ["BeliefEnv", "put_rows"]


def put_rows(tensordict: TensorDictBase, idx: torch.Tensor, rows: TensorDictBase,
             skip: tuple = ()) -> TensorDictBase:
    """Write ``rows`` (batch ``(n,)``) into rows ``idx`` ``(n,)`` of ``tensordict`` (batch
    ``(B,)``) and return it, as TorchRL's partial reset merges a reset tensordict: an entry
    that ``rows`` lacks (e.g. the last action) becomes 0 in those rows, an entry that only
    ``rows`` has is added, 0 in the other rows.

    Every entry written is a new tensor (``index_copy``/``index_fill`` out of place): the
    running tensordict shares its entries with the last transition's ``"next"``, which must
    keep the observations that ended the episodes. The entries ``skip`` are left to the caller."""
    keys = list(tensordict.keys(include_nested=True, leaves_only=True))
    for key in keys:
        if key in skip:
            continue
        value, new = tensordict.get(key), rows.get(key, None)
        if new is None:
            value = value.index_fill(0, idx, 0)
        elif new.dtype == value.dtype:
            value = value.index_copy(0, idx, new)
        else:  # TorchRL's torch.where promotes the two dtypes; so does this
            mask = torch.zeros(value.shape[0], dtype=torch.bool, device=value.device).index_fill_(0, idx, True)
            full = new.new_zeros(value.shape[0], *new.shape[1:]).index_copy_(0, idx, new)
            value = torch.where(mask.reshape(-1, *[1] * (value.dim() - 1)), full, value)
        tensordict.set(key, value)
    for key in rows.keys(include_nested=True, leaves_only=True):
        if key not in skip and key not in keys:
            new = rows.get(key)
            tensordict.set(key, new.new_zeros(tensordict.shape[0], *new.shape[1:]).index_copy_(0, idx, new))
    return tensordict


class BeliefEnv(TransformedEnv):
    """``TransformedEnv(base, BeliefTransform)`` whose auto-reset touches only the done envs'
    rows (module docstring). Everything but :meth:`maybe_reset` is TorchRL's ``TransformedEnv``:
    ``step``, ``reset``, ``rollout``, the specs, appending transforms, collectors.

    :meth:`maybe_reset` takes the row path while the env has exactly one
    :class:`~dbelief.rl.transforms.BeliefTransform`, the base env offers ``reset_envs``, its
    only reset key is the root ``"_reset"`` and the tensordict is a plain ``TensorDict`` of the
    env's batch size with the root ``"done"`` entry; in any other case it is TorchRL's own.

    Args:
        env: the base env (the domain's).
        transform: its belief transform.
    """

    def row_path_transform(self) -> BeliefTransform | None:
        """The one belief transform of the row path, or ``None`` where the generic path must run."""
        t = self.transform
        if isinstance(t, Compose):
            if len(t) != 1:
                return None
            t = t[0]
        if not isinstance(t, BeliefTransform) or not callable(getattr(self.base_env, "reset_envs", None)):
            return None
        return t

    def maybe_reset(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Reset the envs whose ``"done"`` is set (the output of ``step_mdp``) and return
        the tensordict with their first observations and reset beliefs in their rows."""
        transform = self.row_path_transform()
        done = tensordict.get("done", None) if isinstance(tensordict, TensorDict) else None
        if (transform is None or done is None or list(self.reset_keys) != ["_reset"]
                or tensordict.batch_size != self.batch_size or "_reset" in tensordict.keys()):
            return super().maybe_reset(tensordict)
        idx = done.reshape(-1).nonzero().squeeze(-1)
        if idx.numel() == 0:
            return tensordict
        rows = transform.reset_rows(self.base_env.reset_envs(idx))
        return put_rows(tensordict, idx, rows)

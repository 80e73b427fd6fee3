"""The transformed fetch env that :func:`~dbelief.rl.builders.make_env` returns: ``FetchEnv``
under a ``BeliefTransform``, with TorchRL's auto-reset done on the reset envs' rows only.

TorchRL's ``step_and_maybe_reset`` resets the envs that are done through the generic path:
``maybe_reset`` → ``reset`` builds a reset tensordict of the whole batch and merges it into the
running one with ``torch.where`` over every entry. At ``B = 4096`` with a few dozen envs done
per step that is a memory pass over every ``(B, ...)`` entry and a dozen Python-level
tensordict calls for a handful of rows. :class:`BeliefEnv` resets only the done envs
(:meth:`FetchEnv.reset_envs <dbelief.domains.fetch.env.FetchEnv.reset_envs>`, then the reset belief
of model §3 by :meth:`BeliefTransform.reset_rows
<dbelief.rl.transforms.BeliefTransform.reset_rows>`) and copies those rows in; the result is
TorchRL's, entry for entry and bit for bit (a test compares the two). The step before it
calls ``FetchEnv._step`` and ``BeliefTransform._step`` directly, without the generic
``TransformedEnv.step``'s per-call Python work (:meth:`BeliefEnv._step_and_maybe_reset`).
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.envs import Compose, TransformedEnv

from dbelief.domains.fetch.env import FetchEnv
from dbelief.rl.transforms import BeliefTransform, belief_key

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
    """``TransformedEnv(FetchEnv, BeliefTransform)`` whose auto-reset touches only the done
    envs' rows (module docstring), after a direct step (:meth:`_step_and_maybe_reset`).
    Everything else is TorchRL's ``TransformedEnv``: ``step``, ``reset``, ``rollout``, the
    specs, appending transforms, collectors.

    :meth:`maybe_reset` (what ``step_and_maybe_reset`` calls after ``step_mdp``) takes the
    row path while the env is exactly a :class:`~dbelief.domains.fetch.env.FetchEnv` under one
    :class:`~dbelief.rl.transforms.BeliefTransform` and the tensordict is a plain
    ``TensorDict`` of the env's batch size with the root ``"done"`` entry; in any other case
    (another transform appended, a ``"_reset"`` entry already set, ...) it is TorchRL's own.

    Args:
        env: the base :class:`~dbelief.domains.fetch.env.FetchEnv`.
        transform: its belief transform.
    """

    def _belief_transform(self) -> BeliefTransform | None:
        """The one belief transform of the row path, or ``None`` where the generic path must run."""
        t = self.transform
        if isinstance(t, Compose):
            if len(t) != 1:
                return None
            t = t[0]
        if not isinstance(t, BeliefTransform) or not isinstance(self.base_env, FetchEnv):
            return None
        return t

    def _step_and_maybe_reset(self, tensordict: TensorDictBase) -> tuple[TensorDictBase, TensorDictBase]:
        """TorchRL's ``step_and_maybe_reset`` (the transition, and the root of the next step
        with the done envs reset), with the step itself taken directly: ``FetchEnv._step``,
        then ``BeliefTransform._step``, into ``"next"`` of the input. TorchRL's generic
        ``step`` would add only Python work here: a shallow copy of the input for the inverse
        transforms (there are none), the done entries completed and the reward reshaped
        (``FetchEnv`` writes them whole, in the specs' shapes), no partial steps. ``step_mdp``,
        the post-step hooks and :meth:`maybe_reset` are TorchRL's and this class's as before.
        Any other case (see :meth:`maybe_reset`; an input with ``"next"`` or ``"_step"``, on
        another device, type checks on) takes TorchRL's own path."""
        transform = self._belief_transform()
        if (transform is None or type(tensordict) is not TensorDict or tensordict.device != self.device
                or tensordict.batch_size != self.batch_size or self.run_type_checks
                or self.__dict__.get("_torchrl_native_autoreset", False)
                or "next" in tensordict.keys() or "_step" in tensordict.keys()):
            return super()._step_and_maybe_reset(tensordict)
        next_tensordict = transform._step(tensordict, self.base_env._step(tensordict))
        tensordict.set("next", next_tensordict)
        tensordict, tensordict_ = self._post_step_mdp_hooks(tensordict, self._step_mdp(tensordict))
        return tensordict, self.maybe_reset(tensordict_)

    def maybe_reset(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Reset the envs whose ``"done"`` is set (the output of ``step_mdp``) and return
        the tensordict with their first observations and reset beliefs in their rows."""
        transform = self._belief_transform()
        done = tensordict.get("done", None) if isinstance(tensordict, TensorDict) else None
        if (transform is None or done is None or not self._simple_done
                or tensordict.batch_size != self.batch_size or "_reset" in tensordict.keys()):
            return super().maybe_reset(tensordict)
        idx = done.reshape(-1).nonzero().squeeze(-1)
        if idx.numel() == 0:
            return tensordict
        if transform.state_key is not None:
            return put_rows(tensordict, idx, transform.reset_rows(self.base_env.reset_envs(idx)))
        # A factored state: the reset rows' states go straight into the stacked state (which
        # the step just wrote, so reading it stacks nothing), and the beliefs become its views
        # again, so the next step reads it as it is. The same values as copying the rows'
        # beliefs into each belief.
        running = transform.read_state(tensordict)
        rows = self.base_env.reset_envs(idx)
        state = running.index_copy(0, idx, transform.reset_state(rows))
        beliefs = tuple(belief_key(a) for a in transform.attributes)
        put_rows(tensordict, idx, rows, skip=beliefs)
        return transform.write_state(tensordict, state)

"""Beliefs trained by the RL loss (``learner.train_belief=true``, docs/model.md §7d): each
stored transition carries the raw inputs of the belief recursion over the last ``L`` steps, so
that an update can run the recursion again — through the learnable filter and revision — and
let the TD loss reach their parameters.

A transition at step ``t`` of env ``e`` stores a *window*: the observations, actions, contexts
and episode starts (``is_init``) of steps ``t − L + 1 .. t + 1`` (``L + 1`` steps, the last one
being the transition's next step) and the *carry*, the filter's state at ``t − L`` with the
action and context taken there. :meth:`BeliefTransform.scan
<dbelief.rl.transforms.BeliefTransform.scan>` from the carry over the window gives ``b_t`` and
``b_{t+1}`` as functions of the filter's parameters; the gradient through ``b_t`` is truncated at
the carry (truncated back-propagation through time over ``L`` steps). An episode that starts
inside the window resets there (``is_init``), as the env did.

The carry is the belief the env computed with the parameters of that time (detached): after
an update the stored carries lag the current parameters, the usual price of truncation.
"""

from __future__ import annotations

import itertools

import torch
from tensordict import TensorDict, TensorDictBase

from dbelief.rl.transforms import CONTEXT_KEY, INIT_KEY, BeliefTransform, belief_key, obs_key

__all__ = ["BeliefWindows", "WINDOW_KEY", "CARRY_KEY", "trained_belief"]

#: Where a transition's window (``(B, L + 1)``) and carry (``(B,)``) are stored.
WINDOW_KEY = "belief_window"
CARRY_KEY = "belief_carry"


class BeliefWindows:
    """The last ``L + 1`` steps of every env, to attach to each transition its window and carry.

    Args:
        transform: the env's :class:`~dbelief.rl.transforms.BeliefTransform` (its filter must
            carry a factored state: ``filter=factored`` or ``projected``).
        length: ``L >= 1``, the steps the gradient flows back through before ``b_t``.

    Shapes, for ``B`` envs and ``n`` attributes: a window's observations ``(B, L + 1, n)``
    (one key per attribute), actions, contexts and ``is_init`` ``(B, L + 1)``; the carry's state
    ``(B, *state)`` (the factored state ``(n, M_max)``).
    """

    def __init__(self, transform: BeliefTransform, length: int):
        if isinstance(length, bool) or not isinstance(length, int) or length < 1:
            raise ValueError(f"learner.belief_window must be an integer >= 1, got {length!r}")
        if transform.state_key is not None:
            raise ValueError("learner.train_belief: filter=exact has no learnable parts; use "
                             "filter=projected (its K) or a method with a revision (its β, r)")
        self.transform, self.length = transform, int(length)
        self.obs_keys = [obs_key(a) for a in transform.attributes]
        self.ring: TensorDict | None = None  # (B, L + 1): steps t - L .. t, with their states
        self.first: torch.Tensor | None = None  # (B,): whether the next root step starts an episode

    def _step_of(self, root: TensorDictBase) -> TensorDict:
        """One step's entry, ``(B,)``: observations, action, context, is_init, state."""
        B = root.batch_size[0]
        first = (torch.ones(B, dtype=torch.bool, device=root.device) if self.first is None
                 else self.first)
        return TensorDict({**{k: root.get(k) for k in self.obs_keys},
                           "action": root.get("action").long(), CONTEXT_KEY: root.get(CONTEXT_KEY),
                           INIT_KEY: first.clone(),
                           "state": self.transform.read_state(root).detach()}, batch_size=[B])

    def attach(self, transition: TensorDictBase) -> TensorDictBase:
        """Write the window and the carry of each of the ``B`` transitions (``transition``'s
        root is step ``t``, its ``"next"`` step ``t + 1``) under :data:`WINDOW_KEY` and
        :data:`CARRY_KEY`, and advance the rings."""
        step = self._step_of(transition)
        if self.ring is None or self.ring.batch_size[0] != step.batch_size[0]:
            # The first call: steps before t are t itself, each an episode start (a carry is
            # never read across one).
            self.ring = torch.stack([step] * (self.length + 1), 1)
        self.ring = torch.cat([self.ring[:, 1:], step.unsqueeze(1)], 1)
        nxt = transition.get("next")
        B = step.batch_size[0]
        last = TensorDict({**{k: nxt.get(k) for k in self.obs_keys},
                           "action": torch.zeros(B, dtype=torch.long, device=step.device),
                           CONTEXT_KEY: nxt.get(CONTEXT_KEY),
                           INIT_KEY: torch.zeros(B, dtype=torch.bool, device=step.device)},
                          batch_size=[B])
        window = torch.cat([self.ring[:, 1:].exclude("state"), last.unsqueeze(1)], 1)
        carry = self.ring[:, 0].select("state", "action", CONTEXT_KEY)
        transition.set(WINDOW_KEY, window.to_dict())  # plain leaves: a (B,) entry of the buffer
        transition.set(CARRY_KEY, carry)
        self.first = nxt.get("done").reshape(B).clone()
        return transition

    def beliefs(self, batch: TensorDictBase) -> TensorDictBase:
        """``batch`` (``(N,)`` sampled transitions, or ``(N, T)`` slices, with windows) with its belief keys at the
        root (``b_t``, differentiable in the filter's and the revision's parameters) and under
        ``"next"`` (``b_{t+1}``, detached: the TD target is not differentiated) recomputed by
        the transform's recursion from the carry over the window."""
        shape, L = batch.batch_size, self.length
        flat = batch.reshape(-1)  # a DRQN batch of slices is (N, T): every step has its window
        window = TensorDict(dict(flat.get(WINDOW_KEY).items()), batch_size=[flat.batch_size[0], L + 1])
        out, _ = self.transform.scan(window, flat.get(CARRY_KEY))
        batch = batch.clone(False)
        for a in self.transform.attributes:
            key = belief_key(a)
            b = out.get(key)
            batch.set(key, b[:, L - 1].reshape(*shape, -1))
            batch.set(("next", key), b[:, L].detach().reshape(*shape, -1))
        return batch

    def state_dict(self) -> dict:
        return {"ring": None if self.ring is None else self.ring.to_dict(),
                "first": None if self.first is None else self.first.clone()}

    def load_state_dict(self, state: dict) -> None:
        """Restore what :meth:`state_dict` returned, on the transform's device (a checkpoint
        is read onto the CPU)."""
        ring, first = state["ring"], state["first"]
        module = self.transform.update
        device = next(itertools.chain(module.parameters(), module.buffers())).device
        if ring is None:
            self.ring, self.first = None, None
            return
        B = next(iter(ring.values())).shape[0]
        self.ring = TensorDict(ring, batch_size=[B, self.length + 1]).to(device)
        self.first = None if first is None else first.to(device)


def trained_belief(belief: BeliefTransform | None, length: int) -> tuple[BeliefWindows, list]:
    """The windows and the trainable parameters of ``belief`` for a learner with
    ``train_belief`` (DQN, DRQN): the projected filter's ``K`` and a revision's β, r, where
    they are learnable. A ``ValueError`` naming ``learner.train_belief`` where there is no
    belief (``filter=none``) or nothing in it to learn."""
    if belief is None:
        raise ValueError("learner.train_belief needs the env's belief: filter=none has none to "
                         "train (make_learner passes a filter's transform)")
    windows = BeliefWindows(belief, length)
    params = [p for p in belief.update.parameters() if p.requires_grad]
    if not params:
        raise ValueError("learner.train_belief: this filter and method have nothing to learn; use "
                         "filter=projected (its K) or a method with a revision (its β, r)")
    return windows, params

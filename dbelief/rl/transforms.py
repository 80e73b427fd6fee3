"""The belief update as a TorchRL transform (model §3, §6; paper Algorithm 2).

:class:`BeliefTransform` is the only bridge between :class:`~dbelief.core.update.BeliefUpdate`
(plain tensors, torch only) and the tensordict: it reads the observation keys, carries the
belief state in the tensordict like an RNN state, and writes ``belief_x``, ``belief_y``,
``belief_l`` for every filter.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Composite
from torchrl.envs import Transform

from dbelief.core.update import BeliefUpdate

__all__ = ["BeliefTransform", "belief_key", "obs_key", "CONTEXT_KEY", "INIT_KEY"]

#: The tensordict key of the fully observed context, one integer per env (docs/model.md, "The
#: model"; fetch: ``heading * 2 + holding``).
CONTEXT_KEY = "context"
#: The key that marks the first step of an episode in a recorded tensordict (TorchRL's
#: ``InitTracker`` writes it).
INIT_KEY = "is_init"


def belief_key(attribute: str) -> str:
    """The tensordict key of an attribute's belief: ``belief_x``, ``belief_y``, ``belief_l``."""
    return f"belief_{attribute}"


def obs_key(attribute: str) -> str:
    """The tensordict key of an attribute's observation: ``obs_x``, ...; every env writes these."""
    return f"obs_{attribute}"


class BeliefTransform(Transform):
    """Runs a :class:`~dbelief.core.update.BeliefUpdate` on each observation.

    Paper Algorithm 2, lines 5-8: the filter step (Eq. 1), then the revision with each
    attribute's bias belief. Reads ``obs_<attribute>`` and ``context`` (the fully observed
    context, docs/model.md "The model") from the env, and the ``action``. The belief lives in the tensordict, like an RNN state: the previous
    one is read from the root tensordict at ``t`` and the new one written to ``("next", ...)``.
    A factored state is the beliefs ``belief_x``, ``belief_y``, ``belief_l`` themselves; any
    other state (the exact filter's joint) is carried under ``state_key``, with its marginals
    under the same three keys, so learners see the same keys for every filter. At a reset the
    first observation updates the initial belief with no prediction (model §3); TorchRL's
    ``"_reset"`` mask keeps the other envs' beliefs.

    Called on a tensordict with a time dim (``forward``, e.g. a recording or a rollout of batch
    ``(..., T)``), it runs the recursion over that dim offline and writes the belief keys at
    every step, the first step of an episode marked by ``is_init`` (see :meth:`scan`).

    Args:
        update: the belief update (filter, revision, bias and initial belief).
        compile: step with ``torch.compile(update.step)``: the eager step itself, traced (any
            filter and revision, a user's own too). Equal to the eager step up to float rounding.
        state_key: where a state that is not the factored belief is carried (required then).

    Examples:
        >>> from hydra import compose, initialize_config_dir
        >>> from dbelief import make_env
        >>> from dbelief.runtime.paths import CONF_DIR
        >>> with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        ...     cfg = compose("config", overrides=["method=proposed"])
        >>> env = make_env(cfg, batch_size=8)
        >>> env.reset()["belief_x"].shape
        torch.Size([8, 13])
    """

    def __init__(self, update: BeliefUpdate, compile: bool = False, state_key: str | None = None):
        if not isinstance(update, BeliefUpdate):
            raise TypeError(f"update must be a BeliefUpdate, got {type(update).__name__}")
        if not update.factored and state_key is None:
            raise ValueError(f"state_key: {type(update.filter).__name__}'s state needs a key to live under")
        attrs = tuple(update.filter.attributes)
        out_keys = [belief_key(a) for a in attrs] + ([] if update.factored else [state_key])
        super().__init__(
            in_keys=[obs_key(a) for a in attrs] + [CONTEXT_KEY, "action"], out_keys=out_keys,
        )
        self.update = update
        self.state_key = None if update.factored else state_key
        self.compile = bool(compile)
        self._compiled = None

    # ------------------------------------------------------------------ the parts
    @property
    def compiled(self) -> bool:
        """Whether the step runs ``torch.compile``'d: ``compile=True`` and stepped at least once
        (the compilation happens on the first step)."""
        return self._compiled is not None

    @property
    def attributes(self) -> tuple[str, ...]:
        return tuple(self.update.filter.attributes)

    @property
    def filter(self):
        return self.update.filter

    @property
    def revision(self):
        return self.update.revision

    @property
    def knowledge(self):
        return self.update.knowledge

    @property
    def init(self):
        return self.update.init

    @property
    def dtype(self) -> torch.dtype:
        return self.update.dtype

    def biases(self) -> dict[str, torch.Tensor]:
        """The bias belief of each attribute (Eq. 6)."""
        return self.update.biases()

    # ------------------------------------------------------------------ tensordict <-> state
    def observations(self, td: TensorDictBase) -> torch.Tensor:
        """``(..., n_attr)`` observed values, in :attr:`attributes` order."""
        return torch.stack([td.get(obs_key(a)) for a in self.attributes], dim=-1)

    def read_state(self, td: TensorDictBase) -> torch.Tensor:
        """The filter's state in ``td``: the entry under ``state_key``, or the factored state
        ``(..., n_attr, M_max)`` stacked from the belief keys."""
        if self.state_key is not None:
            return td.get(self.state_key)
        return self.update.filter.stack({a: td.get(belief_key(a)) for a in self.attributes})

    def write_state(self, td: TensorDictBase, state: torch.Tensor) -> TensorDictBase:
        """Write ``state`` (and its marginals under the belief keys) into ``td``."""
        if self.state_key is not None:
            td.set(self.state_key, state)
        for a, b in self.update.marginals(state).items():
            td.set(belief_key(a), b)
        return td

    def _step_fn(self):
        if not self.compile:
            return self.update.step
        if self._compiled is None:
            self._compiled = torch.compile(self.update.step, dynamic=False)
        return self._compiled

    # ------------------------------------------------------------------ TorchRL hooks
    def reset_state(self, rows: TensorDictBase) -> torch.Tensor:
        """The filter's reset state ``b^0`` (model §3, §6) of envs whose first observations are
        ``rows`` (batch ``(n,)``): ``(n, *state)``."""
        return self.update.reset(self.observations(rows), context=rows.get(CONTEXT_KEY))

    def reset_rows(self, rows: TensorDictBase) -> TensorDictBase:
        """Write the reset belief ``b^0`` (model §3, §6) of envs whose first observations are
        ``rows`` (batch ``(n,)``) into ``rows`` and return it: the rows that a partial reset
        puts into the running tensordict (:class:`~dbelief.rl.belief_env.BeliefEnv`)."""
        return self.write_state(rows, self.reset_state(rows))

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        mask = tensordict.get("_reset", None) if tensordict is not None else None
        if mask is None or bool(mask.all()):
            return self.reset_rows(tensordict_reset)
        # Only the envs being reset get a new belief; TorchRL takes the others' beliefs from
        # the input tensordict, so their rows here are never read (zeros). Computing just the
        # reset rows keeps a partial reset at large B far cheaper than a full belief step.
        idx = mask.reshape(-1).nonzero().squeeze(-1)
        obs = torch.stack([tensordict_reset.get(obs_key(a)).index_select(0, idx)
                           for a in self.attributes], dim=-1)
        sub = self.update.reset(obs, context=tensordict_reset.get(CONTEXT_KEY).index_select(0, idx))
        state = sub.new_zeros(tensordict_reset.shape[0], *sub.shape[1:]).index_copy_(0, idx, sub)
        return self.write_state(tensordict_reset, state)

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        # T is conditioned on the context before the action (model §3).
        state = self._step_fn()(
            self.read_state(tensordict), tensordict.get("action").long(), self.observations(next_tensordict),
            tensordict.get(CONTEXT_KEY),
        )
        return self.write_state(next_tensordict, state)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """The belief keys at every step of a tensordict whose last batch dim is time."""
        return self.scan(tensordict)[0]

    def scan(self, tensordict: TensorDictBase, carry: TensorDictBase | None = None):
        """Run the belief recursion over the last batch dim of ``tensordict`` (time).

        Each step ``t`` holds its observation keys, ``context`` and the ``action`` taken
        after observing (a TorchRL rollout's root keys, or a recording's);
        ``is_init`` (``(..., T)`` or ``(..., T, 1)``) marks the first step of an episode, where
        the belief is reset. The belief at ``t`` is written at ``t``, as ``_step`` would write
        it into ``("next", ...)`` of ``t - 1``.

        Args:
            tensordict: batch ``(..., T)``.
            carry: what a previous ``scan`` returned, to continue a stream (e.g. truncated
                back-propagation through time over windows); ``None``: the first step resets.

        Returns:
            ``(tensordict, carry)``: the input with the belief keys written, and the state
            after its last step with the conditioning (action, context) of that step.
        """
        obs = self.observations(tensordict)
        action = tensordict.get("action").long()
        context = tensordict.get(CONTEXT_KEY)
        first = tensordict.get(INIT_KEY, None)
        first = torch.zeros_like(context, dtype=torch.bool) if first is None else first.reshape(context.shape)
        state = None if carry is None else carry.get("state")

        # Step t is conditioned on the action and the context of t - 1 (model §3).
        def before(x, key):
            prev = x[..., :1] if carry is None else carry.get(key).unsqueeze(-1)
            return torch.cat([prev.to(x.dtype), x[..., :-1]], -1)

        states = self.update.scan(obs, before(action, "action"), before(context, CONTEXT_KEY),
                                  first, state, now=context)
        self.write_state(tensordict, states)
        time = tensordict.batch_dims - 1
        last = TensorDict({"state": states.select(time, -1), "action": action[..., -1],
                           CONTEXT_KEY: context[..., -1]},
                          batch_size=tensordict.batch_size[:-1])
        return tensordict, last

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        B = observation_spec.shape
        dev = observation_spec.device
        if self.state_key is not None:
            shape = tuple(self.update.prior().shape)
            observation_spec[self.state_key] = Bounded(0.0, 1.0, shape=(*B, *shape), dtype=self.dtype, device=dev)
        for a, M in self.update.filter.sizes().items():
            observation_spec[belief_key(a)] = Bounded(0.0, 1.0, shape=(*B, M), dtype=self.dtype, device=dev)
        return observation_spec

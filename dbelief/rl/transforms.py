"""The belief filter and revision as a TorchRL transform (SPEC §3, §6; paper Algorithm 2)."""

from __future__ import annotations

import contextlib
from collections.abc import Mapping

import torch
from tensordict import TensorDictBase
from torch import nn
from torchrl.data import Bounded, Composite
from torchrl.envs import Transform

from dbelief.core.factored import FactoredFilter

__all__ = ["BeliefTransform", "BeliefTransformBase", "belief_key", "OBS_KEYS"]

OBS_KEYS = {"x": "obs_x", "y": "obs_y", "l": "obs_l"}


def belief_key(attribute: str) -> str:
    """The tensordict key of an attribute's belief: ``belief_x``, ``belief_y``, ``belief_l``."""
    return f"belief_{attribute}"


class BeliefTransformBase(Transform):
    """What every belief transform shares: the TorchRL hooks, written once over a belief
    *state* that a subclass defines (paper Algorithm 2, lines 5-8).

    Subclasses implement :meth:`initial_state` (the reset update, SPEC §3), :meth:`next_state`
    (one filter step and the revision), :meth:`read_state` / :meth:`write_state` (where the
    state lives in the tensordict), :meth:`marginals` (the ``belief_x``, ``belief_y``,
    ``belief_l`` that policies see) and :meth:`transform_observation_spec`. The same methods
    serve offline filtering of recorded trajectories (``dbelief.rl.trajectories``), so a belief
    computed there is the one the transform would give in RL.
    """

    def __init__(self, attributes: tuple[str, ...]):
        super().__init__(
            in_keys=[OBS_KEYS[a] for a in attributes] + ["heading", "holding", "action"],
            out_keys=[belief_key(a) for a in attributes],
        )
        self._attributes = tuple(attributes)

    @property
    def attributes(self) -> tuple[str, ...]:
        return self._attributes

    def observations(self, td: TensorDictBase) -> torch.Tensor:
        """``(..., n_attr)`` observed values, in :attr:`attributes` order."""
        return torch.stack([td.get(OBS_KEYS[a]) for a in self.attributes], dim=-1)

    def initial_state(self, obs: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def next_state(self, state, obs, action, heading, holding) -> torch.Tensor:
        raise NotImplementedError

    def marginals(self, state: torch.Tensor) -> dict[str, torch.Tensor]:
        raise NotImplementedError

    def read_state(self, td: TensorDictBase) -> torch.Tensor:
        raise NotImplementedError

    def write_state(self, td: TensorDictBase, state: torch.Tensor) -> TensorDictBase:
        raise NotImplementedError

    # ------------------------------------------------------------------ TorchRL hooks
    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        obs = self.observations(tensordict_reset)
        mask = tensordict.get("_reset", None) if tensordict is not None else None
        if mask is None or bool(mask.all()):
            return self.write_state(tensordict_reset, self.initial_state(obs))
        # Only the envs being reset get a new belief; TorchRL takes the others' beliefs from
        # the input tensordict, so their rows here are never read. Computing just the reset
        # rows keeps a partial reset at large B far cheaper than a full belief step.
        idx = mask.reshape(-1).nonzero().squeeze(-1)
        sub = self.initial_state(obs[idx])
        state = sub.new_zeros(obs.shape[0], *sub.shape[1:])
        state[idx] = sub
        return self.write_state(tensordict_reset, state)

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        # T is conditioned on the fully observable attributes before the action (SPEC §3).
        state = self.next_state(
            self.read_state(tensordict), self.observations(next_tensordict),
            tensordict.get("action").long(), tensordict.get("heading"), tensordict.get("holding"),
        )
        return self.write_state(next_tensordict, state)


def _fused_step(belief, obs, action, heading, holding, T_all, Z, offset, n_headings, n_holding,
                bias, kind, beta, r, threshold):
    """The eager step's math (``FactoredFilter.step_stacked`` then the revision) as one
    function of tensors, for ``torch.compile``."""
    from dbelief.core.factored import bayes_update
    from dbelief.core.revision import jeffrey, normalize

    cond = (action * n_headings + heading) * n_holding + holding.long()
    prior = (belief.unsqueeze(-2) @ T_all[cond.unsqueeze(-1) + offset]).squeeze(-2)
    lik = Z[torch.arange(Z.shape[0], device=obs.device), obs]
    b = bayes_update(prior, lik)
    if kind in ("jeffrey", "proposed"):
        b = jeffrey(b, bias, beta, r, threshold.to(b))
    if kind in ("normalize", "proposed"):
        b = normalize(b, bias, beta, r)
    return b


class BeliefTransform(BeliefTransformBase):
    """Runs the factored filter and the method's revision on each observation.

    Paper Algorithm 2, lines 5-8: for every attribute, the filter step (Eq. 1), then the
    revision with that attribute's bias belief. The belief lives in the tensordict under
    ``belief_x``, ``belief_y``, ``belief_l`` (declared in the observation spec), like an RNN
    state: the previous belief is read from the root tensordict at ``t`` and the revised one
    written to ``("next", ...)``. At a reset the first observation updates the method's initial
    belief with no prediction (SPEC §3); TorchRL's ``"_reset"`` mask keeps the other envs'
    beliefs. The state is the zero-padded stack ``(..., n_attr, M_max)``.

    Args:
        filter: the :class:`~dbelief.core.factored.FactoredFilter`.
        revision: a module called as ``revision(belief, bias)`` (e.g.
            :class:`~dbelief.core.revision.JeffreyNormalization`).
        biases: the bias belief ``b*`` of each attribute (Eq. 6), ``(M,)`` each; fixed buffers.
            Leave it out when ``knowledge`` is given.
        init: ``"uniform"`` or ``"bias"`` (the initial belief, SPEC §6).
        dtype: dtype of the beliefs in the tensordict.
        knowledge: a :class:`~dbelief.core.knowledge.Knowledge`. If it is learnable, the biases are
            recomputed from its current parameters (differentiably) whenever they changed or
            gradients are on; fixed knowledge just gives the buffers once.
        compile: compute the belief step (filter and revision) with one ``torch.compile``d
            function. It applies to fixed transitions, fixed knowledge and the built-in hard
            revisions (``NoRevision``, ``Normalization``, ``JeffreyRevision`` and
            ``JeffreyNormalization`` with temperature 0, not learnable) with gradients off;
            anything else runs eagerly. Equal to the eager step up to float rounding.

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

    def __init__(
        self,
        filter: FactoredFilter,
        revision: nn.Module,
        biases: Mapping[str, torch.Tensor] | None = None,
        init: str = "uniform",
        dtype: torch.dtype = torch.float32,
        knowledge: nn.Module | None = None,
        compile: bool = False,
    ):
        if init not in ("uniform", "bias"):
            raise ValueError(f"init must be 'uniform' or 'bias', got {init!r}")
        if (biases is None) == (knowledge is None):
            raise ValueError("give exactly one of biases and knowledge")
        attrs = filter.attributes
        super().__init__(attrs)
        self.filter = filter
        self.revision = revision
        self.init = init
        self.dtype = dtype
        # Learnable knowledge is asked for biases (they follow its parameters); fixed knowledge
        # is reduced to bias buffers once (and kept only so that it can be saved).
        self.knowledge = knowledge
        self.learnable_knowledge = bool(getattr(knowledge, "learnable", False))
        if biases is None:
            with torch.no_grad():
                biases = knowledge.biases()
        self._bias_cache = None
        self._scoped_bias = None
        # Built-in revisions are exact on zero-padded stacked beliefs (padded values have zero
        # belief and zero bias); others are applied attribute by attribute.
        self.stacked_revision = bool(getattr(revision, "padding_safe", False))
        sizes = filter.sizes()
        for a in attrs:
            b = torch.as_tensor(biases[a])
            if b.shape != (sizes[a],):
                raise ValueError(
                    f"bias of {a!r} has shape {tuple(b.shape)}, expected ({sizes[a]},)"
                )
            self.register_buffer(f"bias_{a}", b.detach().to(dtype))
        self.register_buffer("bias_stack", filter.stack({a: getattr(self, f"bias_{a}") for a in attrs}))
        self.compile = bool(compile)
        self._compiled = None
        self.register_buffer("uniform_stack", filter.stack(
            {a: torch.full((M,), 1.0 / M, dtype=dtype) for a, M in sizes.items()}
        ))

    def biases(self) -> dict[str, torch.Tensor]:
        if self.learnable_knowledge:
            return self.filter.unstack(self.current_bias_stack())
        return {a: getattr(self, f"bias_{a}") for a in self.attributes}

    @contextlib.contextmanager
    def bias_scope(self):
        """Within this block the biases are computed once (with gradients, if on) and reused
        every step: for a window of steps between two optimizer updates of the knowledge."""
        self._scoped_bias = self._compute_bias_stack() if self.learnable_knowledge else None
        try:
            yield
        finally:
            self._scoped_bias = None

    def current_bias_stack(self) -> torch.Tensor:
        """The stacked biases ``(n_attr, M_max)`` for this step (SPEC §4, Eq. 6)."""
        if not self.learnable_knowledge:
            return self.bias_stack
        if self._scoped_bias is not None:
            return self._scoped_bias
        if torch.is_grad_enabled():
            return self._compute_bias_stack()
        # Without gradients the biases only change when an optimizer step changed the
        # knowledge, so they are recomputed then and not every step.
        version = self.knowledge.version()
        if self._bias_cache is None or self._bias_cache[0] != version:
            self._bias_cache = (version, self._compute_bias_stack())
        return self._bias_cache[1]

    def _compute_bias_stack(self) -> torch.Tensor:
        b = self.knowledge.biases()
        return self.filter.stack({a: b[a].to(self.bias_stack) for a in self.attributes})

    @property
    def init_stack(self) -> torch.Tensor:
        """The stacked initial belief of the method (SPEC §6)."""
        return self.current_bias_stack() if self.init == "bias" else self.uniform_stack

    def revise(self, stacked: torch.Tensor, bias_stack: torch.Tensor | None = None) -> torch.Tensor:
        """Apply the method's revision to stacked ``(..., n_attr, M_max)`` beliefs."""
        bias_stack = self.current_bias_stack() if bias_stack is None else bias_stack
        if self.stacked_revision:
            return self.revision(stacked, bias_stack)
        biases = self.filter.unstack(bias_stack)
        beliefs = {a: self.revision(b, biases[a]) for a, b in self.filter.unstack(stacked).items()}
        return self.filter.stack(beliefs)

    # ------------------------------------------------------------------ belief state
    def initial_state(self, obs: torch.Tensor) -> torch.Tensor:
        """``b^0 ∝ Z(o^0 | f) b_init(f)``, then the revision (SPEC §3, §6)."""
        return self.revise(self.filter.reset_stacked(obs, self.init_stack.to(self.dtype)))

    def next_state(self, state, obs, action, heading, holding) -> torch.Tensor:
        """One filter step (Eq. 1) and the revision, on stacked beliefs."""
        if self.compile:
            args = self._compiled_args()
            if args is not None:
                if self._compiled is None:
                    self._compiled = torch.compile(_fused_step, dynamic=False)
                return self._compiled(state, obs, action, heading, holding, *args)
        return self.revise(self.filter.step_stacked(state, obs, action, heading, holding))

    def _compiled_args(self):
        """The tensors and constants of the compiled step, or ``None`` where it does not apply
        (the eager step runs then)."""
        from dbelief.core.revision import JeffreyNormalization, JeffreyRevision, NoRevision, Normalization

        ff, rev = self.filter, self.revision
        if (torch.is_grad_enabled() and any(p.requires_grad for p in self.parameters())) \
                or ff.learnable_transitions or self.learnable_knowledge:
            return None
        kind = {NoRevision: "none", Normalization: "normalize", JeffreyRevision: "jeffrey",
                JeffreyNormalization: "proposed"}.get(type(rev))
        if kind is None or getattr(rev, "learnable", False):
            return None
        if kind == "none":
            beta, r, threshold = None, 0.0, None
        else:
            if kind != "normalize" and rev.relaxed():
                return None
            beta, r = rev.beta, float(rev.r)
            threshold = rev.threshold if kind != "normalize" else None
        dtype = self.dtype
        T_all, Z, _, _ = ff._fixed_tables(dtype)
        f0 = next(iter(ff.filters.values()))
        bias = self.current_bias_stack().to(dtype)
        return (T_all, Z, ff.attr_offset, f0.n_headings, f0.n_holding, bias, kind, beta, r, threshold)

    def marginals(self, state: torch.Tensor) -> dict[str, torch.Tensor]:
        return self.filter.unstack(state)

    def read_state(self, td: TensorDictBase) -> torch.Tensor:
        return self.filter.stack({a: td.get(belief_key(a)) for a in self.attributes})

    def write_state(self, td: TensorDictBase, state: torch.Tensor) -> TensorDictBase:
        for a, b in self.filter.unstack(state).items():
            td.set(belief_key(a), b)
        return td

    def _observations(self, td: TensorDictBase) -> torch.Tensor:
        return self.observations(td)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        B = observation_spec.shape
        for a, M in self.filter.sizes().items():
            observation_spec[belief_key(a)] = Bounded(
                0.0, 1.0, shape=(*B, M), dtype=self.dtype, device=observation_spec.device
            )
        return observation_spec

"""The belief filter and revision as a TorchRL transform (SPEC §3, §6; paper Algorithm 2)."""

from __future__ import annotations

from collections.abc import Mapping

import torch
from tensordict import TensorDictBase
from torch import nn
from torchrl.data import Bounded, Composite
from torchrl.envs import Transform

from dbelief.filter import FactoredFilter

__all__ = ["BeliefTransform", "belief_key"]

OBS_KEYS = {"x": "obs_x", "y": "obs_y", "l": "obs_l"}


def belief_key(attribute: str) -> str:
    """The tensordict key of an attribute's belief: ``belief_x``, ``belief_y``, ``belief_l``."""
    return f"belief_{attribute}"


class BeliefTransform(Transform):
    """Runs the factored filter and the method's revision on each observation.

    Paper Algorithm 2, lines 5-8: for every attribute, the filter step (Eq. 1), then the
    revision with that attribute's bias belief. The belief lives in the tensordict under
    ``belief_x``, ``belief_y``, ``belief_l`` (declared in the observation spec), like an RNN
    state: the previous belief is read from the root tensordict at ``t`` and the revised one
    written to ``("next", ...)``. At a reset the first observation updates the method's initial
    belief with no prediction (SPEC §3); TorchRL's ``"_reset"`` mask keeps the other envs'
    beliefs.

    Args:
        filter: the :class:`~dbelief.filter.FactoredFilter`.
        revision: a module called as ``revision(belief, bias)`` (e.g.
            :class:`~dbelief.revision.JeffreyNormalization`).
        biases: the bias belief ``b*`` of each attribute (Eq. 6), ``(M,)`` each.
        init: ``"uniform"`` or ``"bias"`` (the initial belief, SPEC §6).
        dtype: dtype of the beliefs in the tensordict.

    Examples:
        >>> from omegaconf import OmegaConf
        >>> from dbelief import make_env
        >>> cfg = OmegaConf.load("conf/config.yaml")  # doctest: +SKIP
        >>> env = make_env(cfg, batch_size=8)  # doctest: +SKIP
        >>> env.reset()["belief_x"].shape  # doctest: +SKIP
        torch.Size([8, 13])
    """

    def __init__(
        self,
        filter: FactoredFilter,
        revision: nn.Module,
        biases: Mapping[str, torch.Tensor],
        init: str = "uniform",
        dtype: torch.dtype = torch.float32,
    ):
        if init not in ("uniform", "bias"):
            raise ValueError(f"init must be 'uniform' or 'bias', got {init!r}")
        attrs = filter.attributes
        super().__init__(
            in_keys=[OBS_KEYS[a] for a in attrs] + ["heading", "holding", "action"],
            out_keys=[belief_key(a) for a in attrs],
        )
        self.filter = filter
        self.revision = revision
        self.init = init
        self.dtype = dtype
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
            self.register_buffer(f"bias_{a}", b.to(dtype))
        self.register_buffer("bias_stack", filter.stack(self.biases()))
        uniform = {a: torch.full((M,), 1.0 / M, dtype=dtype) for a, M in sizes.items()}
        init_beliefs = self.biases() if init == "bias" else uniform
        self.register_buffer("init_stack", filter.stack(init_beliefs))

    @property
    def attributes(self) -> tuple[str, ...]:
        return self.filter.attributes

    def biases(self) -> dict[str, torch.Tensor]:
        return {a: getattr(self, f"bias_{a}") for a in self.attributes}

    def revise(self, stacked: torch.Tensor) -> torch.Tensor:
        """Apply the method's revision to stacked ``(..., n_attr, M_max)`` beliefs."""
        if self.stacked_revision:
            return self.revision(stacked, self.bias_stack)
        biases = self.biases()
        beliefs = {a: self.revision(b, biases[a]) for a, b in self.filter.unstack(stacked).items()}
        return self.filter.stack(beliefs)

    def _observations(self, td: TensorDictBase) -> torch.Tensor:
        return torch.stack([td.get(OBS_KEYS[a]) for a in self.attributes], dim=-1)

    def _write(self, td: TensorDictBase, stacked: torch.Tensor) -> TensorDictBase:
        for a, b in self.filter.unstack(stacked).items():
            td.set(belief_key(a), b)
        return td

    # ------------------------------------------------------------------ TorchRL hooks
    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        obs = self._observations(tensordict_reset)
        mask = tensordict.get("_reset", None) if tensordict is not None else None
        if mask is None or bool(mask.all()):
            b0 = self.revise(self.filter.reset_stacked(obs, self.init_stack))
        else:
            # Only the envs being reset get a new belief; TorchRL takes the others' beliefs from
            # the input tensordict, so their rows here are never read. Computing just the reset
            # rows keeps a partial reset at large B far cheaper than a full belief step.
            idx = mask.reshape(-1).nonzero().squeeze(-1)
            sub = self.revise(self.filter.reset_stacked(obs[idx], self.init_stack))
            b0 = torch.zeros(*obs.shape[:-1], *self.init_stack.shape, dtype=sub.dtype, device=sub.device)
            b0[idx] = sub
        return self._write(tensordict_reset, b0)

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        prev = self.filter.stack({a: tensordict.get(belief_key(a)) for a in self.attributes})
        # T is conditioned on the fully observable attributes before the action (SPEC §3).
        b = self.filter.step_stacked(
            prev, self._observations(next_tensordict), tensordict.get("action").long(),
            tensordict.get("heading"), tensordict.get("holding"),
        )
        return self._write(next_tensordict, self.revise(b))

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        B = observation_spec.shape
        for a, M in self.filter.sizes().items():
            observation_spec[belief_key(a)] = Bounded(
                0.0, 1.0, shape=(*B, M), dtype=self.dtype, device=observation_spec.device
            )
        return observation_spec

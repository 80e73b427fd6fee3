"""Any :class:`~dbelief.core.model.FactoredPOMDP` as a batched TorchRL environment.

The env samples from the model and nothing else (docs/model.md, "The model"): a start pair
``(n, c)`` from ``model.start``, then per step one of the ``S`` successors of ``(a, c, n)`` by
its probability, with its reward, termination and next context, and each attribute's
observation from its ``Z_i``. Every draw comes from the env's own ``torch.Generator``; all
``B`` envs step together, and the envs that are done are reset through TorchRL's ``"_reset"``
mask. A domain may ship a faster sampler of its own (the fetch task's
:class:`~dbelief.domains.fetch.env.FetchEnv`); this one serves every model.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Mapping, Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from dbelief.core.model import FactoredPOMDP

__all__ = ["ModelEnv", "resolve_model", "as_batch_size", "step_specs"]


def as_batch_size(batch_size, name: str = "batch_size") -> torch.Size:
    """``B``, ``[B]`` or ``torch.Size([B])`` as ``torch.Size([B])`` (TorchRL's convention is a
    list or ``torch.Size``; an int is accepted as the one dim), ``B >= 1``.

    Raises:
        TypeError: for anything that is neither an int nor a sequence of ints.
        ValueError: for more than one dim, or ``B < 1``.
    """
    ints = lambda v: all(isinstance(d, int) and not isinstance(d, bool) for d in v)  # noqa: E731
    if isinstance(batch_size, int) and not isinstance(batch_size, bool):
        dims = [batch_size]
    elif isinstance(batch_size, Sequence) and not isinstance(batch_size, str) and ints(batch_size):
        dims = list(batch_size)
    else:
        raise TypeError(f"{name} must be an int, a list of ints or a torch.Size, got {batch_size!r}")
    if len(dims) != 1 or dims[0] < 1:
        raise ValueError(f"{name} must be [B] with B >= 1, got {dims}")
    return torch.Size(dims)


def step_specs(batch_size: torch.Size, n_actions: int) -> tuple[Categorical, Unbounded, Composite]:
    """The action, reward and done specs that every dbelief env shares: one integer action in
    ``0 .. n_actions - 1``, a float32 reward ``(B, 1)`` and bool ``done``, ``terminated``,
    ``truncated`` ``(B, 1)``."""
    B = batch_size
    done = Categorical(2, shape=(*B, 1), dtype=torch.bool)
    return (Categorical(n_actions, shape=B, dtype=torch.long), Unbounded(shape=(*B, 1), dtype=torch.float32),
            Composite(done=done.clone(), terminated=done.clone(), truncated=done.clone(), shape=B))


def resolve_model(model, model_args: Mapping | None = None) -> FactoredPOMDP:
    """A :class:`FactoredPOMDP` from itself, a callable returning one, or the dotted path of
    such a callable (``"pkg.module.make_model"``), called with ``model_args``.

    Raises:
        ValueError: naming ``env.model`` where the path does not import or the result is no
            model.
    """
    args = dict(model_args or {})
    if isinstance(model, str):
        mod, _, attr = model.rpartition(".")
        try:
            model = getattr(importlib.import_module(mod), attr)
        except (ImportError, AttributeError, ValueError) as e:
            raise ValueError(f"env.model: cannot import {model!r} ({e})") from None
    if isinstance(model, Callable) and not isinstance(model, FactoredPOMDP):
        model = model(**args)
    elif args:
        raise ValueError("env.model_args: given, but env.model is already a model")
    if not isinstance(model, FactoredPOMDP):
        raise ValueError(f"env.model must give a FactoredPOMDP, got {type(model).__name__}")
    return model


class ModelEnv(EnvBase):
    """A batched TorchRL env that samples a :class:`~dbelief.core.model.FactoredPOMDP`.

    Keys: ``obs_<attribute>`` for every partially observable attribute; ``context`` (one
    integer) and each context attribute under its own name; ``success``; with
    ``return_state=True`` also ``("state", <attribute>)`` (for fitting and diagnostics;
    policies must not read it). Action: one integer in ``0 .. A - 1``.

    Args:
        model: the model, a callable returning one, or its dotted path (:func:`resolve_model`).
        model_args: keyword arguments of that callable.
        max_steps: truncation length (>= 1).
        return_state: also write the true hidden attributes under ``"state"``.
        batch_size: ``B``, ``[B]`` or ``torch.Size([B])``.
        device: torch device of all tensors.
        seed: seed of the env's own ``torch.Generator``.

    Examples:
        >>> from dbelief.domains.fetch import FetchMap
        >>> m = FetchMap(map=["1#2", "hhh"], areas="12h", hall="h", target=[0, 0], object=[0, 2])
        >>> env = ModelEnv(m.model(), max_steps=20, batch_size=4, seed=0)
        >>> td = env.rollout(5, break_when_any_done=False)
        >>> td["next", "obs_x"].shape, int(td["context"].max()) < 8
        (torch.Size([4, 5]), True)
    """

    def __init__(self, model, model_args: Mapping | None = None, max_steps: int = 200,
                 return_state: bool = False, batch_size=(1,), device=None, seed: int | None = None):
        self.model = resolve_model(model, model_args)
        if isinstance(max_steps, bool) or not isinstance(max_steps, int) or max_steps < 1:
            raise ValueError(f"env.max_steps must be an integer >= 1, got {max_steps!r}")
        super().__init__(batch_size=as_batch_size(batch_size), device=device)
        self.max_steps = max_steps
        self.return_state = bool(return_state)
        m, dev = self.model, self.device
        self.rng = torch.Generator(device=dev)
        self.rng.manual_seed(torch.seed() if seed is None else int(seed))
        tables = (m.successor, m.prob, m.next_context, m.reward, m.terminated, m.success)
        # One (action, context) layout for every outcome table: the widest any of them has.
        self._A1 = max(t.shape[0] for t in tables)
        self._C1 = max(t.shape[1] for t in tables)
        flat = lambda t: t.expand(self._A1, self._C1, *t.shape[2:]).reshape(-1, *t.shape[2:]).to(dev)  # noqa: E731
        self._succ = flat(m.successor)
        self._cdf = flat(m.prob.cumsum(-1).float())
        self._next_c = flat(m.next_context)
        self._reward = flat(m.reward.float())
        self._term = flat(m.terminated)
        self._success = flat(m.success)
        self._values = m.states.to(dev)
        self._ctx_values = m.context_values().to(dev)
        self._obs_cdf = {a: Z.cumsum(-1).float().to(dev) for a, Z in m.observation.items()}
        self._obs0_cdf = {a: Z.cumsum(-1).float().to(dev) for a, Z in m.observation0.items()}
        self._start = m.start.reshape(-1).to(dev)
        B = self.batch_size[0]
        self._n = torch.zeros(B, dtype=torch.long, device=dev)
        self._c = torch.zeros(B, dtype=torch.long, device=dev)
        self._t = torch.zeros(B, dtype=torch.long, device=dev)
        self._obs = torch.zeros(len(m.attributes), B, dtype=torch.long, device=dev)
        self._make_specs()

    def _make_specs(self):
        B, m = self.batch_size, self.model
        obs = {f"obs_{a}": Categorical(m.obs_sizes[a], shape=B, dtype=torch.long) for a in m.attributes}
        obs["context"] = Categorical(m.n_contexts, shape=B, dtype=torch.long)
        for name, size in m.context_sizes.items():
            obs[name] = Categorical(size, shape=B, dtype=torch.long)
        obs["success"] = Categorical(2, shape=(*B, 1), dtype=torch.bool)
        if self.return_state:
            obs["state"] = Composite({a: Categorical(M, shape=B, dtype=torch.long) for a, M in m.sizes.items()},
                                     shape=B)
        self.observation_spec = Composite(obs, shape=B)
        self.action_spec, self.reward_spec, self.full_done_spec = step_specs(B, m.n_actions)

    def _set_seed(self, seed: int | None):
        self.rng.manual_seed(int(seed) if seed is not None else torch.seed())

    # ------------------------------------------------------------------ sampling
    @staticmethod
    def _draw(cdf_rows: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """Inverse-CDF draws: ``cdf_rows (n, K)``, ``u (n,)`` in ``[0, 1)`` -> ``(n,)`` in
        ``0 .. K - 1``: the first ``k`` with ``u < cdf[k]``, i.e. the number of entries ``<= u``
        (so a ``u`` of exactly 0, which ``torch.rand`` can return, never draws a value of
        probability 0 at the row's start)."""
        return (cdf_rows <= u.unsqueeze(-1)).sum(-1).clamp_max(cdf_rows.shape[-1] - 1)

    def _observe(self, n, a, c, first: bool) -> torch.Tensor:
        """``(k, B')`` observations of hidden states ``n`` after action ``a`` from context ``c``."""
        u = torch.rand(len(self.model.attributes), n.shape[0], generator=self.rng, device=self.device)
        out = []
        for k, attr in enumerate(self.model.attributes):
            f = self._values[n, k]
            if first:
                cdf = self._obs0_cdf[attr]
                rows = cdf[0, f] if cdf.shape[0] == 1 else cdf[c, f]
            else:
                cdf = self._obs_cdf[attr]
                ai = a if cdf.shape[0] > 1 else torch.zeros_like(a)
                ci = c if cdf.shape[1] > 1 else torch.zeros_like(c)
                rows = cdf[ai, ci, f]
            out.append(self._draw(rows, u[k]))
        return torch.stack(out)

    def _td(self, n, c, obs, success, done) -> TensorDict:
        m = self.model
        data = {f"obs_{a}": obs[k] for k, a in enumerate(m.attributes)}
        data["context"] = c
        for j, name in enumerate(m.context_sizes):
            data[name] = self._ctx_values[c, j]
        data["success"] = success
        data.update(done)
        if self.return_state:
            data["state"] = TensorDict({a: self._values[n, k] for k, a in enumerate(m.attributes)},
                                       batch_size=[n.shape[0]])
        return TensorDict(data, batch_size=[n.shape[0]], device=self.device)

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        B = self.batch_size[0]
        pick = torch.multinomial(self._start, B, replacement=True, generator=self.rng)
        n, c = pick // self.model.n_contexts, pick % self.model.n_contexts
        obs = self._observe(n, None, c, first=True)
        mask = None
        if tensordict is not None and "_reset" in tensordict.keys():
            mask = tensordict.get("_reset").reshape(B)
        if mask is None:
            self._n, self._c, self._t, self._obs = n, c, torch.zeros_like(self._t), obs
        else:
            self._n = torch.where(mask, n, self._n)
            self._c = torch.where(mask, c, self._c)
            self._t = torch.where(mask, torch.zeros_like(self._t), self._t)
            self._obs = torch.where(mask, obs, self._obs)
        falses = torch.zeros(B, 1, dtype=torch.bool, device=self.device)
        done = {"done": falses, "terminated": falses.clone(), "truncated": falses.clone()}
        return self._td(self._n, self._c, self._obs.clone(), falses.clone(), done)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        B = self.batch_size[0]
        a = tensordict.get("action").reshape(B).long()
        k = (a if self._A1 > 1 else torch.zeros_like(a)) * self._C1 + (self._c if self._C1 > 1 else 0)
        u = torch.rand(B, generator=self.rng, device=self.device)
        s = self._draw(self._cdf[k, self._n], u)
        n2 = self._succ[k, self._n, s]
        c2 = self._next_c[k, self._n, s]
        reward = self._reward[k, self._n, s]
        terminated = self._term[k, self._n, s]
        success = self._success[k, self._n, s]
        obs = self._observe(n2, a, self._c, first=False)
        self._n, self._c, self._obs = n2, c2, obs
        self._t = self._t + 1
        truncated = (self._t >= self.max_steps) & ~terminated
        done = {"reward": reward.unsqueeze(-1), "done": (terminated | truncated).unsqueeze(-1),
                "terminated": terminated.unsqueeze(-1), "truncated": truncated.unsqueeze(-1)}
        return self._td(n2, c2, obs.clone(), success.unsqueeze(-1), done)

    # ------------------------------------------------------------------ state for checkpoints
    def state(self) -> dict[str, torch.Tensor]:
        """Everything needed to continue the envs exactly: hidden state, context, step count,
        last observations and the generator."""
        return {"n": self._n, "c": self._c, "t": self._t, "obs": self._obs, "rng": self.rng.get_state()}

    def load_state(self, state: dict[str, torch.Tensor]) -> None:
        self._n, self._c, self._t, self._obs = (state[k].to(self.device) for k in ("n", "c", "t", "obs"))
        self.rng.set_state(state["rng"])

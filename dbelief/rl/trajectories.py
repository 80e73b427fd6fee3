"""Recorded trajectories with the true state, the belief recursion run offline over them, and
belief-quality metrics. Shared by ``dbelief.fit`` and ``dbelief.belief_eval``.

A recording is a :class:`~tensordict.TensorDict` of batch shape ``(B, T)``: ``B`` env streams
of ``T`` steps each, episodes following one another inside a stream (``first`` marks the step
that starts one). Keys: ``obs`` ``(B, T, 3)`` (``o_x, o_y, o_l``), ``heading``, ``holding``,
``action`` (the action taken after the observation at ``t``), ``first`` and ``state``
``(B, T, 3)`` (the true ``x, y, l``). The belief of every method is computed from the same
recording, so all methods see the same seeds, actions and observations.
"""

from __future__ import annotations

import functools

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.data import Categorical
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType, set_exploration_type

from dbelief.domains.fetch.grid import ATTRIBUTES, FetchMap
from dbelief.domains.fetch.planning import shortest_path_actions
from dbelief.rl.learners.base import SeededEGreedy
from dbelief.rl.rollout import Rollout
from dbelief.rl.transforms import CONTEXT_KEY, INIT_KEY, belief_key, obs_key

__all__ = [
    "ShortestPathPolicy", "BehaviourPolicy", "collect", "check_recording", "split_streams",
    "as_rollout", "belief_rollout", "nll_per_step", "belief_metrics",
]

KEYS = ("obs", "heading", "holding", "action", "first", "state")


@functools.lru_cache(maxsize=8)
def _shortest_path_table(fetch_map: FetchMap) -> torch.Tensor:
    # Planning loops over every (x, y, d, h) in Python (seconds); a map is frozen and hashable,
    # so its table is computed once per process.
    return shortest_path_actions(fetch_map)


class ShortestPathPolicy(TensorDictModuleBase):
    """The first action of a shortest path to success from the *true* ``(x, y, d, h)``
    (:func:`~dbelief.domains.fetch.planning.shortest_path_actions`). Needs ``return_state=True``.

    Reads ``("state", "x")``, ``("state", "y")``, ``heading``, ``holding``; writes ``"action"``.
    """

    in_keys = [("state", "x"), ("state", "y"), "heading", "holding"]
    out_keys = ["action"]

    def __init__(self, fetch_map: FetchMap, device=None):
        super().__init__()
        self.register_buffer("table", _shortest_path_table(fetch_map).to(device))

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        s = td.get("state")
        return td.set("action", self.table[s.get("x"), s.get("y"), td.get("heading"),
                                           td.get("holding").long()])


class BehaviourPolicy(TensorDictModuleBase):
    """The behaviour policy of a recording: ``policy``'s greedy action (``policy`` runs with
    exploration off), then with probability ``epsilon`` a uniformly random action instead
    (:class:`~dbelief.rl.learners.base.SeededEGreedy`, drawing from ``generator``: first the
    coins ``(B,)``, then the random actions ``(B,)``). The random actions are part of the
    behaviour, so they are drawn whatever the exploration type (the ε-greedy step runs under
    ``ExplorationType.RANDOM``).

    The default behaviour of ``dbelief.fit`` is the shortest-path policy with ``epsilon = 0.2``:
    a uniformly random policy crashes into a wall within a few steps and never leaves the hall.

    Args:
        policy: a policy module (a learner's :attr:`policy`, :class:`ShortestPathPolicy`).
        epsilon: probability of a random action, in ``[0, 1]``.
        n_actions: size of the action space.
        generator: the source of the coins and random actions.
    """

    out_keys = ["action"]

    def __init__(self, policy, epsilon: float, n_actions: int, generator: torch.Generator):
        if not 0.0 <= float(epsilon) <= 1.0:
            raise ValueError(f"epsilon must be in [0, 1], got {epsilon!r}")
        super().__init__()
        self.in_keys = list(policy.in_keys)
        self.policy = policy
        self.explore = SeededEGreedy(Categorical(int(n_actions), device=generator.device),
                                     float(epsilon), generator=generator)

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            td = self.policy(td)
        with set_exploration_type(ExplorationType.RANDOM):
            return self.explore(td)


@torch.no_grad()
def collect(env: EnvBase, policy, steps: int) -> TensorDict:
    """Step the batched ``env`` (made with ``return_state=True``) for ``steps`` steps under the
    policy module ``policy``; finished episodes are reset in place
    (:class:`~dbelief.rl.rollout.Rollout`). Returns a ``(B, steps)`` recording.

    The observation that ends an episode is not recorded (the next step holds the reset
    observation of the new episode), so every recorded step has a successor in its episode or
    starts one.
    """
    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    B = env.batch_size[0]
    rec = {k: [] for k in KEYS}
    rollout = Rollout(env, policy)
    first = torch.ones(B, dtype=torch.bool, device=env.device)
    for _ in range(steps):
        td = rollout.step()  # the observation at t with its action, and "next"
        s = td.get("state")
        rec["obs"].append(torch.stack([td.get("obs_x"), td.get("obs_y"), td.get("obs_l")], -1))
        rec["heading"].append(td.get("heading"))
        rec["holding"].append(td.get("holding"))
        rec["action"].append(td.get("action"))
        rec["first"].append(first)
        rec["state"].append(torch.stack([s.get("x"), s.get("y"), s.get("l")], -1))
        first = td.get(("next", "done")).reshape(B)
    return TensorDict({k: torch.stack(v, 1).cpu() for k, v in rec.items()}, batch_size=[B, steps])


def check_recording(data, sizes: dict[str, int], where: str = "trajectories",
                    require_state: bool = True) -> TensorDict:
    """Validate a recording (e.g. one loaded from a file) before anything is fitted on it.
    With ``require_state=False`` the true ``state`` may be absent (a robot's own log of actions
    and observations, enough for the observation-only fit, model §3d).

    Raises:
        ValueError: naming the problem: a missing key, a wrong shape, NaN or a non-integer
            value, or a value outside its range.
    """
    if not isinstance(data, (dict, TensorDict)):
        raise ValueError(f"{where}: expected a recording (a TensorDict or dict), got {type(data).__name__}")
    keys = KEYS if require_state or "state" in data.keys() else tuple(k for k in KEYS if k != "state")
    missing = [k for k in keys if k not in data.keys()]
    if missing:
        raise ValueError(f"{where}: missing entries {missing}")
    obs = torch.as_tensor(data["obs"])
    if obs.ndim != 3 or obs.shape[-1] != 3:
        raise ValueError(f"{where}: obs must have shape (B, T, 3), got {tuple(obs.shape)}")
    B, T = obs.shape[:2]
    out = {}
    ranges = {"heading": 4, "holding": 2, "action": 4, "first": 2}
    for k in keys:
        v = torch.as_tensor(data[k])
        if v.is_floating_point():
            if torch.isnan(v).any():
                raise ValueError(f"{where}: {k} contains NaN")
            if (v != v.round()).any() or not torch.isfinite(v).all():
                raise ValueError(f"{where}: {k} has non-integer values")
        want = (B, T, 3) if k in ("obs", "state") else (B, T)
        if tuple(v.shape) != want:
            raise ValueError(f"{where}: {k} has shape {tuple(v.shape)}, expected {want}")
        v = v.long()
        highs = [sizes[a] for a in ATTRIBUTES] if k in ("obs", "state") else [ranges[k]]
        hi = torch.tensor(highs).expand_as(v) if k in ("obs", "state") else torch.full_like(v, highs[0])
        if ((v < 0) | (v >= hi)).any():
            raise ValueError(f"{where}: {k} has values outside their range {highs}")
        out[k] = v.bool() if k in ("holding", "first") else v
    if T and not bool(out["first"][:, 0].all()):
        raise ValueError(f"{where}: every stream must start an episode (first[:, 0] all true)")
    return TensorDict(out, batch_size=[B, T])


def split_streams(data: TensorDict, val_fraction: float, min_each: int = 1) -> tuple[TensorDict, TensorDict]:
    """Split a recording into training and validation streams (the last ones validate).

    Raises:
        ValueError: if either part would have fewer than ``min_each`` streams.
    """
    if not 0.0 < float(val_fraction) < 1.0:
        raise ValueError(f"fit.val_fraction must be in (0, 1), got {val_fraction!r}")
    B = data.batch_size[0]
    n_val = int(round(B * float(val_fraction)))
    n_train = B - n_val
    if n_val < min_each or n_train < min_each:
        raise ValueError(
            f"too few trajectories for the train/validation split: {B} stream(s) with "
            f"val_fraction={val_fraction} gives {n_train} for training and {n_val} for "
            f"validation (need at least {min_each} each; raise fit.num_envs)"
        )
    return data[:n_train], data[n_train:]


def as_rollout(data: TensorDict) -> TensorDict:
    """A recording's steps under the keys of a TorchRL rollout (``obs_x``, ``obs_y``,
    ``obs_l``, ``heading``, ``holding``, ``context``, ``action``, ``is_init``), batch ``(B, T)``:
    what :meth:`~dbelief.rl.transforms.BeliefTransform.scan` reads."""
    obs = data["obs"]
    keys = {obs_key(a): obs[..., k] for k, a in enumerate(ATTRIBUTES)}
    keys.update({k: data[k] for k in ("heading", "holding", "action")}, **{INIT_KEY: data["first"]})
    keys[CONTEXT_KEY] = data["heading"] * 2 + data["holding"].long()
    return TensorDict(keys, batch_size=data.batch_size)


def belief_rollout(transform, data: TensorDict, t0: int = 0, t1: int | None = None, state=None):
    """Run ``transform``'s belief recursion over steps ``t0 .. t1 - 1`` of a recording.

    This is the transform's own recursion over a time dim (its ``forward`` /
    :meth:`~dbelief.rl.transforms.BeliefTransform.scan`), so the beliefs are the ones it
    produces in RL. ``state`` is what the call for the steps before ``t0`` returned (``None``
    at ``t0 = 0``). Returns ``({attr: (B, t1 - t0, M)}, state)``; the marginals are
    differentiable in the transform's parameters.
    """
    T = data.batch_size[1]
    t1 = T if t1 is None else t1
    td, state = transform.scan(as_rollout(data[:, t0:t1]), state)
    return {a: td.get(belief_key(a)) for a in transform.attributes}, state


def _p_true(marginals: dict, truth: torch.Tensor) -> torch.Tensor:
    """``(B, T, n_attr)`` probability each marginal gives the true value."""
    return torch.stack(
        [marginals[a].gather(-1, truth[..., k : k + 1]).squeeze(-1) for k, a in enumerate(ATTRIBUTES)], -1
    )


def nll_per_step(marginals: dict, truth: torch.Tensor, floor: float = 1e-12) -> torch.Tensor:
    """``-Σ_a log b_a(true a)`` at every step, ``(B, T)``; probabilities are floored at
    ``floor`` so that one impossible event does not make a mean infinite."""
    return -torch.log(_p_true(marginals, truth).clamp_min(floor)).sum(-1)


def belief_metrics(marginals: dict, truth: torch.Tensor, floor: float = 1e-12, bins: int = 10) -> dict:
    """Belief quality against the true ``x, y, l`` over every recorded step.

    - ``nll``: mean over steps of ``-Σ_a log b_a(true a)`` (nats, floored as in
      :func:`nll_per_step`).
    - ``brier``: mean over steps and attributes of ``Σ_j (b(j) - 1[j = true])²``.
    - ``accuracy``: fraction of (step, attribute) where the top-1 value is the true one.
    - ``ece``: expected calibration error of the top-1 confidence, ``bins`` equal-width bins,
      pooled over steps and attributes.

    Returns those four and ``per_attribute`` (the first three for each attribute) and
    ``reliability`` (per bin: mean confidence, accuracy, count).
    """
    truth = truth.long()
    p = _p_true(marginals, truth)
    nll_a = -torch.log(p.double().clamp_min(floor)).mean((0, 1))
    brier_a, acc_a, conf, correct = [], [], [], []
    for k, a in enumerate(ATTRIBUTES):
        b = marginals[a].double()
        onehot = torch.nn.functional.one_hot(truth[..., k], b.shape[-1]).double()
        brier_a.append(((b - onehot) ** 2).sum(-1).mean())
        c, top = b.max(-1)
        hit = (top == truth[..., k]).double()
        acc_a.append(hit.mean())
        conf.append(c.reshape(-1))
        correct.append(hit.reshape(-1))
    conf, correct = torch.cat(conf), torch.cat(correct)
    idx = (conf * bins).long().clamp(0, bins - 1)
    n = torch.bincount(idx, minlength=bins).double()
    conf_sum = torch.bincount(idx, conf, minlength=bins)
    acc_sum = torch.bincount(idx, correct, minlength=bins)
    ece = float(((acc_sum - conf_sum).abs()).sum() / conf.numel())
    safe = n.clamp_min(1)
    reliability = [
        {"confidence": float(conf_sum[i] / safe[i]), "accuracy": float(acc_sum[i] / safe[i]), "count": int(n[i])}
        for i in range(bins)
    ]
    return {
        "nll": float(nll_a.sum()),
        "brier": float(torch.stack(brier_a).mean()),
        "accuracy": float(torch.stack(acc_a).mean()),
        "ece": ece,
        "per_attribute": {
            a: {"nll": float(nll_a[k]), "brier": float(brier_a[k]), "accuracy": float(acc_a[k])}
            for k, a in enumerate(ATTRIBUTES)
        },
        "reliability": reliability,
    }


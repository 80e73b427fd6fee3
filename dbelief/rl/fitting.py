"""Fitting belief parameters by gradient descent from recorded trajectories: the library part
of ``python -m dbelief.fit`` (:mod:`dbelief.cli.fit` records, validates, writes the run dir and
drives the epochs), usable on any recording without a run dir.

- :func:`projected_rollout`, :func:`factored_rollout`: the filters' recursions over a
  recording with the predictive log-likelihood of each observation (model §3d);
- :func:`train_epoch`: one pass of truncated back-propagation through time over windows, with
  the state loss (the log-likelihood of the true ``x, y, l`` under the revised belief along the
  filter's recursion: paper Eq. 1 and Algorithm 2, with the method's revision: Eq. 7 /
  Algorithm 1) or the observation loss (``log Σ_c Z(o_t | c) q'_t(c)``, the normalizer of the
  update, from actions and observations alone);
- :func:`evaluate`, :func:`evaluate_nll`: the scores of a recording;
- :func:`compare_knowledge`: knowledge from co-occurrence counts of the visited states vs the
  map's (model §4); :func:`uniform_knowledge`, :func:`revision_values`.

Recordings (:mod:`dbelief.rl.trajectories`) carry ``heading`` and ``holding``; the filters take
the context ``heading * 2 + holding`` (:func:`context_of`).
"""

from __future__ import annotations

import itertools

import torch

from dbelief.core.knowledge import Knowledge, knowledge_from_counts, row_total_variation
from dbelief.domains.fetch.grid import ATTRIBUTES, FetchMap
from dbelief.domains.fetch.projected import GridProjectedFilter
from dbelief.rl.transforms import BeliefTransform
from dbelief.rl.trajectories import belief_metrics, belief_rollout, nll_per_step

__all__ = ["compare_knowledge", "revision_values", "context_of", "projected_rollout",
           "factored_rollout", "rollout_fn", "train_epoch", "evaluate_nll", "evaluate",
           "uniform_knowledge"]


def compare_knowledge(states: torch.Tensor, fetch_map: FetchMap, min_samples: int = 100) -> dict:
    """Knowledge from co-occurrence counts of visited states vs the map's (model §4).

    For each weighting (see :func:`~dbelief.core.knowledge.knowledge_from_counts`) and each
    conditional ``P(of | given)``: the largest total variation over the rows whose conditioning
    value was visited at least ``min_samples`` times, and how many rows those are.
    """
    sizes = dict(zip(ATTRIBUTES, fetch_map.sizes))
    states = states.reshape(-1, len(ATTRIBUTES))
    ref = Knowledge.from_model(fetch_map.model())
    out = {"states": int(states.shape[0]), "min_row_samples": int(min_samples)}
    for weighting in ("visits", "distinct"):
        est = knowledge_from_counts(states, sizes, weighting)
        pairs, worst = {}, 0.0
        for given, of in itertools.permutations(ATTRIBUTES, 2):
            counts = torch.bincount(states[:, ATTRIBUTES.index(given)], minlength=sizes[given])
            rows = counts >= min_samples
            tv = row_total_variation(est.conditional(given, of), ref.conditional(given, of))
            m = float(tv[rows].max()) if rows.any() else float("nan")
            pairs[f"{of}|{given}"] = {"max_tv": m, "rows": int(rows.sum())}
            if rows.any():
                worst = max(worst, m)
        out[weighting] = {"max_tv": worst, "pairs": pairs}
    return out


def revision_values(revision) -> dict[str, float]:
    """The revision's values in their own units (β, r, threshold, temperature)."""
    out = {}
    for name in ("beta", "r", "threshold", "temperature"):
        v = getattr(revision, name, None)
        if isinstance(v, torch.Tensor):
            out[name] = float(v.detach())
    return out


# ---------------------------------------------------------------------- the recursions
def context_of(data, t0: int = 0, t1: int | None = None) -> torch.Tensor:
    """The fully observed context ``heading * 2 + holding`` (the fetch model's, docs/model.md
    "The model") of steps ``t0 .. t1 - 1`` of a recording, ``(B, t1 - t0)`` int64: recordings
    carry ``heading`` and ``holding``, the filters take the context."""
    return data["heading"][:, t0:t1] * 2 + data["holding"][:, t0:t1].long()


def projected_rollout(pf: GridProjectedFilter, data, t0: int = 0, t1: int | None = None, carry=None,
                      dtype=torch.float32):
    """The projected filter (model §3b) over steps ``t0 .. t1 - 1`` of a recording.

    Step ``t`` is the reset update (``reset_step``, uniform ``b_init``) where ``first[:, t]`` (and
    at ``t = 0`` without a ``carry``), else the step with the action and the context
    (:func:`context_of`) of ``t - 1``. Reads ``obs``, ``action``, ``heading``, ``holding``,
    ``first`` only. Returns
    ``({attr: (B, t1 - t0, M)}, log_lik (B, t1 - t0), carry)``, ``log_lik`` the predictive
    log-likelihood of each observation; ``carry`` (the beliefs after ``t1 - 1``) continues.
    """
    t1 = data.batch_size[1] if t1 is None else t1
    obs, first = data["obs"], data["first"]
    action, context = data["action"], context_of(data)
    b = carry
    margs, lls = {a: [] for a in ATTRIBUTES}, []
    for t in range(t0, t1):
        o = obs[:, t]
        if b is None:
            b, ll = pf.reset_step(o, dtype=dtype)
        else:
            b, ll = pf.step_with_likelihood(b, o, action[:, t - 1], context[:, t - 1])
            idx = first[:, t].nonzero().squeeze(-1)
            # Offline: the reset update only for the streams that start an episode here.
            if idx.numel():
                rb, rll = pf.reset_step(o[idx], dtype=dtype)
                b = {a: b[a].index_copy(0, idx, rb[a]) for a in ATTRIBUTES}
                ll = ll.index_copy(0, idx, rll)
        for a in ATTRIBUTES:
            margs[a].append(b[a])
        lls.append(ll)
    return {a: torch.stack(v, 1) for a, v in margs.items()}, torch.stack(lls, 1), b


def factored_rollout(transform: BeliefTransform, data, t0: int = 0, t1: int | None = None, carry=None):
    """The factored filter and the method's revision (:func:`belief_rollout`) over steps
    ``t0 .. t1 - 1``, with the predictive log-likelihood of each observation: the sum over
    attributes of :meth:`~dbelief.core.factored.FactoredFilter.log_normalizers` of the
    prediction from the previous (revised) belief with the action and context of ``t - 1``, or,
    where an episode starts, of the initial belief under the first observation's model ``Z^0``
    with the context of ``t`` (as the filter's reset update reads them). Returns
    ``(marginals, log_lik (B, t1 - t0), carry)`` as :func:`projected_rollout`."""
    t1 = data.batch_size[1] if t1 is None else t1
    marg, new_carry = belief_rollout(transform, data, t0, t1, carry)
    filt, update = transform.update.filter, transform.update
    states = filt.stack(marg)                                   # (B, W, n_attr, M_max)
    first = data["first"][:, t0:t1].clone()
    if carry is None:
        prev = torch.cat([states[:, :1], states[:, :-1]], 1)
        first[:, 0] = True
    else:
        prev = torch.cat([carry["state"].unsqueeze(1).to(states.dtype), states[:, :-1]], 1)
    lo = max(t0 - 1, 0)

    def before(key):  # the step before each of t0 .. t1 - 1 (step 0 reads its own: it starts)
        v = context_of(data) if key == "context" else data[key]
        x = v[:, lo:t1 - 1]
        return torch.cat([v[:, :1], x], 1) if t0 == 0 else x

    action, context = before("action"), before("context")
    obs = data["obs"][:, t0:t1]
    prior = filt.predict(prev, action, context)
    ll = filt.log_normalizers(prior, obs, action, context).sum(-1)
    # Where an episode starts: log Σ_f Z^0(o | f, c) b_init(f), c the context observed with o.
    init = update.prior().to(states.dtype).expand_as(prior)
    z0 = (filt.init_likelihood(obs, states.dtype, context_of(data, t0, t1)) * init).sum(-1)
    ll0 = torch.log(z0.clamp_min(torch.finfo(z0.dtype).tiny)).sum(-1)
    return marg, torch.where(first, ll0, ll), new_carry


def rollout_fn(model, dtype=torch.float32):
    """``rollout(data, t0, t1, carry) -> (marginals, log_lik, carry)`` of ``model``: a
    :class:`GridProjectedFilter` (:func:`projected_rollout`) or a factored
    :class:`BeliefTransform` (:func:`factored_rollout`)."""
    if isinstance(model, GridProjectedFilter):
        return lambda data, t0, t1, carry: projected_rollout(model, data, t0, t1, carry, dtype)
    return lambda data, t0, t1, carry: factored_rollout(model, data, t0, t1, carry)


def _detach(carry):
    if isinstance(carry, dict):
        return {k: v.detach() for k, v in carry.items()}
    return carry.detach()


def _loss(kind, marg, ll, data, t0, t1, floor):
    if kind == "state":
        return nll_per_step(marg, data["state"][:, t0:t1], floor).mean()
    return -ll.mean()


def train_epoch(transform, data, window, optimizer, floor, loss="state", rollout=None) -> float:
    """One pass of truncated BPTT over the streams: the belief is carried across windows but
    its graph is cut at each window boundary. ``loss=observation`` reads no ``state``;
    ``rollout`` is :func:`rollout_fn`'s (``None``: the factored filter's state loss through
    :func:`belief_rollout`). Returns the mean training loss per step."""
    T = data.batch_size[1]
    state, total, n = None, 0.0, 0
    for t0 in range(0, T, window):
        t1 = min(T, t0 + window)
        if rollout is None:  # the state loss of the factored filter, as before model §3d
            marg, state = belief_rollout(transform, data, t0, t1, state)
            ll = None
        else:
            marg, ll, state = rollout(data, t0, t1, state)
        value = _loss(loss, marg, ll, data, t0, t1, floor)
        if not torch.isfinite(value):
            raise FloatingPointError(f"the training loss became {value.item()} at steps {t0}..{t1}")
        optimizer.zero_grad()
        value.backward()
        optimizer.step()
        state = _detach(state)
        total += value.item() * (t1 - t0)
        n += t1 - t0
    return total / n


@torch.no_grad()
def evaluate_nll(transform, data, floor) -> float:
    marg, _ = belief_rollout(transform, data)
    return float(nll_per_step(marg, data["state"], floor).mean())


@torch.no_grad()
def evaluate(model, data, floor, dtype=torch.float32, bins: int = 10) -> dict:
    """Observation NLL (nats per step, minus the mean predictive log-likelihood) of ``model``
    (a :class:`GridProjectedFilter` or a factored :class:`BeliefTransform`) on a recording, and,
    where the recording has the true ``state``, :func:`belief_metrics` (``nll``, ``brier``,
    ``accuracy``, ``ece``: the measures of ``belief_eval``)."""
    marg, ll, _ = rollout_fn(model, dtype)(data, 0, None, None)
    out = {"obs_nll": float(-ll.double().mean())}
    if "state" in data.keys():
        m = belief_metrics(marg, data["state"], floor=floor, bins=bins)
        out.update({k: m[k] for k in ("nll", "brier", "accuracy", "ece")})
    return out


def uniform_knowledge(fetch_map, learnable: bool) -> Knowledge:
    """Pairwise knowledge with no information: every row of every ``P(of | given)`` uniform."""
    sizes = dict(zip(ATTRIBUTES, fetch_map.sizes))
    mats = {(g, o): torch.full((sizes[g], sizes[o]), 1.0 / sizes[o], dtype=torch.float64)
            for g, o in itertools.permutations(ATTRIBUTES, 2)}
    return Knowledge(mats, learnable=learnable)

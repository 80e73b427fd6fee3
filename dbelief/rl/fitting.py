"""Fit belief parameters by gradient descent from trajectories (``python -m dbelief.fit``
runs :func:`fit`; ``dbelief.belief_eval`` uses it and :func:`record`).

Records trajectories with the true state from a behaviour policy (by default the shortest path
on the true state with 20 % random actions), then maximizes the log-likelihood of the true
``x, y, l`` under the revised belief along the filter's recursion (paper Eq. 1 and Algorithm 2,
with the method's revision: Eq. 7 / Algorithm 1), by truncated back-propagation through time
over windows of ``fit.window`` steps. The parameters are the revision's β, r (and threshold,
temperature for a relaxed Jeffrey step), the knowledge matrices' logits (so the bias of Eq. 6)
and optionally the transition tensors. Early stopping on validation streams keeps the best
epoch. Writes into the run dir: ``config.yaml``, ``trajectories.pt``, ``params.pt`` (load it
with ``method=learned method.params=PATH``), ``fit.json`` and ``knowledge.json`` (knowledge
estimated from co-occurrence counts of the visited states, compared with the map's).
"""

from __future__ import annotations

import copy
import itertools
import logging
import math
import time
from pathlib import Path

import torch
from omegaconf import DictConfig, OmegaConf
from tqdm.auto import tqdm

from dbelief.core.knowledge import Knowledge, knowledge_from_counts, row_total_variation
from dbelief.core.update import BeliefUpdate
from dbelief.envs import grid
from dbelief.envs.grid import ATTRIBUTES, FetchMap
from dbelief.rl.builders import make_belief_transform, make_env, make_learner
from dbelief.rl.transforms import BeliefTransform
from dbelief.rl.trajectories import (
    EpsilonPolicy, ShortestPathPolicy, belief_rollout, check_recording, collect, nll_per_step,
    split_streams,
)
from dbelief.runtime.budget import positive_int
from dbelief.runtime.checkpoint import load_checkpoint
from dbelief.runtime.files import atomic_write, write_json
from dbelief.runtime.params import save_params
from dbelief.runtime.rundir import run_dir

log = logging.getLogger("dbelief.fit")

__all__ = ["fit", "record", "behaviour_env_and_policy", "compare_knowledge",
           "revision_values", "evaluate_nll"]


def behaviour_env_and_policy(cfg: DictConfig, num_envs: int, seed: int, start):
    """The recording env (``return_state=True``) and the behaviour policy of ``cfg.fit``.

    ``policy=shortest_path``: the shortest path on the true state; ``policy=checkpoint``: the
    greedy policy of a learner saved by ``dbelief.train`` (its env carries that run's method,
    whose belief the learner reads). Either way with ``epsilon`` random actions
    (:class:`~dbelief.rl.trajectories.EpsilonPolicy`).
    """
    beh = cfg.fit.behaviour
    gen = torch.Generator().manual_seed(int(seed) + 7919)
    if beh.policy == "shortest_path":
        env = make_env(cfg, num_envs, seed=seed, start=start, return_state=True)
        base = ShortestPathPolicy(env.base_env.map, device=env.device)
    elif beh.policy == "checkpoint":
        if not beh.get("checkpoint"):
            raise ValueError("fit.behaviour.policy=checkpoint needs fit.behaviour.checkpoint=PATH")
        ckpt = load_checkpoint(beh.checkpoint)
        pcfg = OmegaConf.create(ckpt["config"])
        if list(pcfg.env.map) != list(cfg.env.map):
            raise ValueError(f"fit.behaviour.checkpoint {beh.checkpoint} was trained on another map")
        env = make_env(pcfg, num_envs, seed=seed, start=start, return_state=True)
        learner = make_learner(pcfg, env, int(pcfg.train.episodes))
        learner.load_state_dict(ckpt["learner"])
        base = learner.policy
    else:
        raise ValueError(f"fit.behaviour.policy must be shortest_path or checkpoint, got {beh.policy!r}")
    return env, EpsilonPolicy(base, beh.epsilon, int(env.action_spec.space.n), gen)


def record(cfg: DictConfig, num_envs: int, steps: int, seed: int, start="hall"):
    """Record ``num_envs`` streams of ``steps`` steps from the behaviour policy of ``cfg.fit``."""
    env, policy = behaviour_env_and_policy(cfg, num_envs, seed, start)
    return collect(env, policy, steps)


def compare_knowledge(states: torch.Tensor, fetch_map: FetchMap, min_samples: int = 100) -> dict:
    """Knowledge from co-occurrence counts of visited states vs the map's (SPEC §4).

    For each weighting (see :func:`~dbelief.core.knowledge.knowledge_from_counts`) and each
    conditional ``P(of | given)``: the largest total variation over the rows whose conditioning
    value was visited at least ``min_samples`` times, and how many rows those are.
    """
    sizes = dict(zip(ATTRIBUTES, fetch_map.sizes))
    states = states.reshape(-1, len(ATTRIBUTES))
    ref = Knowledge.from_map(fetch_map)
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


def _validate(cfg: DictConfig) -> dict:
    f = cfg.fit
    checked = {
        "num_envs": positive_int("fit.num_envs", f.num_envs),
        "steps": positive_int("fit.steps", f.steps),
        "window": positive_int("fit.window", f.window),
        "max_epochs": positive_int("fit.max_epochs", f.max_epochs),
        "patience": positive_int("fit.patience", f.patience),
    }
    if not (isinstance(f.lr, (int, float)) and f.lr > 0 and math.isfinite(f.lr)):
        raise ValueError(f"fit.lr must be a positive number, got {f.lr!r}")
    if f.knowledge not in ("map", "counts"):
        raise ValueError(f"fit.knowledge must be map or counts, got {f.knowledge!r}")
    if f.counts_weighting not in ("visits", "distinct"):
        raise ValueError(f"fit.counts_weighting must be visits or distinct, got {f.counts_weighting!r}")
    if cfg.method.get("transform") is not None:
        raise ValueError(f"method {cfg.method.name!r} has no parameters to fit (it is not a factored method)")
    return checked


def _load_data(path, sizes):
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"fit.data: no trajectories file at {path}")
    try:
        # Plain tensors and containers only (as fit writes them): opening a file runs no code.
        data = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:
        raise ValueError(f"fit.data: {path} is not a readable trajectories file: {e}") from None
    return check_recording(data, sizes, where=f"fit.data {path}")


def _epoch(transform, data, window, optimizer, floor):
    """One pass of truncated BPTT over the streams: the belief is carried across windows but
    its graph is cut at each window boundary."""
    T = data.batch_size[1]
    truth = data["state"]
    state, total, n = None, 0.0, 0
    for t0 in range(0, T, window):
        t1 = min(T, t0 + window)
        marg, state = belief_rollout(transform, data, t0, t1, state)
        loss = nll_per_step(marg, truth[:, t0:t1], floor).mean()
        if not torch.isfinite(loss):
            raise FloatingPointError(f"the training loss became {loss.item()} at steps {t0}..{t1}")
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        state = state.detach()
        total += loss.item() * (t1 - t0)
        n += t1 - t0
    return total / n


@torch.no_grad()
def evaluate_nll(transform, data, floor) -> float:
    marg, _ = belief_rollout(transform, data)
    return float(nll_per_step(marg, data["state"], floor).mean())


def fit(cfg: DictConfig, out: Path | None = None) -> dict:
    """Record (or load) trajectories, fit, and write the run's outputs; returns ``fit.json``'s
    content (its ``val_nll`` is the best validation NLL, nats per step).

    Everything is validated and the data recorded before the first file is written, so a bad
    input leaves an existing run dir as it was.
    """
    checked = _validate(cfg)
    if cfg.get("num_threads"):
        torch.set_num_threads(positive_int("num_threads", cfg.num_threads))
    f = cfg.fit
    fetch_map = grid.fetch_map(cfg.env)
    sizes = dict(zip(ATTRIBUTES, fetch_map.sizes))
    learn = {k: bool(f.learn.get(k, False)) for k in ("revision", "knowledge", "transitions")}
    transform = make_belief_transform(
        cfg, fetch_map, learn_revision=learn["revision"], learn_knowledge=learn["knowledge"],
        learn_transitions=learn["transitions"],
    )
    params = [p for p in transform.parameters() if p.requires_grad]
    if not params and f.knowledge != "counts":
        raise ValueError(
            f"nothing to fit: method {cfg.method.name!r} with fit.learn={dict(learn)} has no trainable "
            "parameters (fit.knowledge=counts estimates the knowledge without gradients)"
        )
    t0 = time.perf_counter()
    if f.get("data"):
        data = _load_data(f.data, sizes)
    else:
        data = record(cfg, checked["num_envs"], checked["steps"], int(f.seed), f.start)
    train_data, val_data = split_streams(data, f.val_fraction)
    record_time = time.perf_counter() - t0
    # A diagnostic of the recording: every recorded state counts (the fit itself uses only
    # the training streams, fit.knowledge=counts included).
    knowledge_report = compare_knowledge(data["state"], fetch_map, int(f.min_row_samples))
    if f.knowledge == "counts":
        est = knowledge_from_counts(train_data["state"].reshape(-1, 3), sizes, f.counts_weighting)
        kn = Knowledge(est.conditionals(), learnable=learn["knowledge"])
        u = transform.update
        transform = BeliefTransform(BeliefUpdate(u.filter, u.revision, bias=kn, init=u.init, dtype=u.dtype))
        params = [p for p in transform.parameters() if p.requires_grad]
    out = Path(out) if out is not None else run_dir(cfg)
    out.mkdir(parents=True, exist_ok=True)
    (out / "config.yaml").write_text(OmegaConf.to_yaml(cfg, resolve=True))
    atomic_write(out / "trajectories.pt", lambda fh: torch.save(data.to_dict(), fh))

    floor = float(f.prob_floor)
    # With nothing trainable (knowledge from counts only) the loop is skipped: zero epochs.
    optimizer = torch.optim.Adam(params, lr=float(f.lr)) if params else None
    initial_val = evaluate_nll(transform, val_data, floor)
    best = {"val_nll": initial_val, "epoch": 0, "state": copy.deepcopy(transform.state_dict())}
    history = [{"epoch": 0, "train_nll": None, "val_nll": initial_val, **revision_values(transform.revision)}]
    log.info("fit %s on %d train / %d val streams x %d steps; initial val NLL %.4f",
             cfg.method.name, train_data.batch_size[0], val_data.batch_size[0], data.batch_size[1], initial_val)
    bar = tqdm(range(1, (checked["max_epochs"] if params else 0) + 1), desc=f"fit {cfg.method.name}", unit="epoch",
               disable=not f.get("progress", True))
    t1 = time.perf_counter()
    stale = 0
    for epoch in bar:
        train_nll = _epoch(transform, train_data, checked["window"], optimizer, floor)
        val_nll = evaluate_nll(transform, val_data, floor)
        history.append({"epoch": epoch, "train_nll": train_nll, "val_nll": val_nll,
                        **revision_values(transform.revision)})
        bar.set_postfix(train=f"{train_nll:.4f}", val=f"{val_nll:.4f}", refresh=False)
        if val_nll < best["val_nll"] - float(f.min_delta):
            best = {"val_nll": val_nll, "epoch": epoch, "state": copy.deepcopy(transform.state_dict())}
            stale = 0
        else:
            stale += 1
            if stale >= checked["patience"]:
                break
    bar.close()
    fit_time = time.perf_counter() - t1
    transform.load_state_dict(best["state"])
    result = {
        "method": cfg.method.name,
        "val_nll": best["val_nll"],
        "initial_val_nll": initial_val,
        "best_epoch": best["epoch"],
        "epochs": len(history) - 1,
        "learn": learn,
        "knowledge_init": f.knowledge,
        "fitted": revision_values(transform.revision),
        "train_streams": train_data.batch_size[0],
        "val_streams": val_data.batch_size[0],
        "steps_per_stream": data.batch_size[1],
        "record_time_s": round(record_time, 3),
        "fit_time_s": round(fit_time, 3),
        "history": history,
    }
    T = transform.filter.transitions() if learn["transitions"] else None
    save_params(out / "params.pt", method=cfg.method.name, revision=transform.revision, knowledge=transform.knowledge,
                sizes=sizes, transitions=T, info={k: v for k, v in result.items() if k != "history"})
    write_json(out / "fit.json", result)
    write_json(out / "knowledge.json", knowledge_report)
    log.info("best val NLL %.4f at epoch %d (from %.4f); fitted %s; params in %s",
             best["val_nll"], best["epoch"], initial_val, result["fitted"], out / "params.pt")
    log.info("knowledge from %d visited states vs the map's: max row TV %.4f (visit counts), %.4f "
             "(distinct states), rows with >= %d samples", knowledge_report["states"],
             knowledge_report["visits"]["max_tv"], knowledge_report["distinct"]["max_tv"],
             knowledge_report["min_row_samples"])
    return result

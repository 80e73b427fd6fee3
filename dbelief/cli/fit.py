"""Fit belief parameters by gradient descent from trajectories: ``python -m dbelief.fit``
(:func:`fit`, behind :func:`main`; ``dbelief.belief_eval`` uses it and :func:`record`).

Records trajectories from a behaviour policy (by default the shortest path on the true state
with 20 % random actions) and fits the filter's parameters by truncated back-propagation
through time over windows of ``fit.window`` steps (:func:`dbelief.rl.fitting.train_epoch`), with
one of two losses (model §3d):

- ``fit.loss=state`` (the default): the log-likelihood of the true ``x, y, l`` under the
  revised belief along the filter's recursion (paper Eq. 1 and Algorithm 2, with the method's
  revision: Eq. 7 / Algorithm 1);
- ``fit.loss=observation``: the one-step predictive log-likelihood of each observation,
  ``log Σ_c Z(o_t | c) q'_t(c)`` (the normalizer of the update), from actions and observations
  alone: the recording's ``state`` is dropped before fitting, so neither the loss nor the early
  stopping can read it. Its training streams are recorded as ``fit.observation`` says (by
  default as for the state loss: from the hall, a crash ending the episode).

The ``filter`` config group picks the filter: ``factored`` (model §3, with the method's revision; the
parameters are the revision's β, r, threshold, temperature, the knowledge matrices' logits and
optionally the transition tensors) or ``projected`` (model §3b, the knowledge ``K(x, y, l)`` as a
softmax per cell over the areas and "wall"; no revision). ``fit.knowledge_init`` starts the
knowledge from the map's or from none (``uniform``: every combination compatible, no walls).
Early stopping on validation streams keeps the best epoch; held-out streams (``fit.heldout``,
by default those of ``belief_eval``) score the result with the true state, evaluation only.
Writes into the run dir: ``config.yaml``, ``trajectories.pt``, ``fit.json``, ``knowledge.json``
(knowledge estimated from co-occurrence counts of the visited states, compared with the map's)
and, for the factored filter, ``params.pt`` (load it with ``method=learned
method.params=PATH``), for the projected filter ``knowledge.pt`` (the learned ``K``) and
``knowledge.png`` (it beside the map's). :func:`main` returns the best validation loss (nats
per step), for Hydra sweepers.

    python -m dbelief.fit fit.loss=observation fit.knowledge_init=uniform filter=projected
"""

from __future__ import annotations

import copy
import logging
import math
import time
from pathlib import Path

import hydra
import torch
from omegaconf import DictConfig, OmegaConf
from tqdm.auto import tqdm

from dbelief._files import atomic_write, write_json
from dbelief.core.knowledge import Knowledge, knowledge_from_counts
from dbelief.core.update import BeliefUpdate
from dbelief.domains.fetch import grid
from dbelief.domains.fetch.grid import ATTRIBUTES, FetchMap
from dbelief.domains.fetch.projected import GridProjectedFilter, map_knowledge
from dbelief.rl.builders import filter_name, make_belief_transform, make_env, make_learner
from dbelief.rl.fitting import (
    compare_knowledge, evaluate, evaluate_nll, revision_values, rollout_fn, train_epoch, uniform_knowledge,
)
from dbelief.rl.params import save_params
from dbelief.rl.trajectories import BehaviourPolicy, ShortestPathPolicy, check_recording, collect, split_streams
from dbelief.rl.transforms import BeliefTransform
from dbelief.runtime.budget import positive_int
from dbelief.runtime.checkpoint import load_checkpoint
from dbelief.runtime.errors import job, run_command
from dbelief.runtime.paths import CONF_DIR
from dbelief.runtime.rundir import run_dir

log = logging.getLogger("dbelief.fit")

__all__ = ["main", "fit", "record", "behaviour_env_and_policy", "save_knowledge"]

LOSSES = ("state", "observation")
FITTABLE = ("factored", "projected")


def behaviour_env_and_policy(cfg: DictConfig, num_envs: int, seed: int, start):
    """The recording env (``return_state=True``) and the behaviour policy of ``cfg.fit``.

    ``policy=shortest_path``: the shortest path on the true state; ``policy=checkpoint``: the
    greedy policy of a learner saved by ``dbelief.train`` (its env carries that run's method,
    whose belief the learner reads). Either way with ``epsilon`` random actions
    (:class:`~dbelief.rl.trajectories.BehaviourPolicy`).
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
    return env, BehaviourPolicy(base, beh.epsilon, int(env.action_spec.space.n), gen)


def record(cfg: DictConfig, num_envs: int, steps: int, seed: int, start="hall"):
    """Record ``num_envs`` streams of ``steps`` steps from the behaviour policy of ``cfg.fit``."""
    env, policy = behaviour_env_and_policy(cfg, num_envs, seed, start)
    return collect(env, policy, steps)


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
    loss, kinit, filt = f.get("loss", "state"), f.get("knowledge_init", "map"), filter_name(cfg)
    if loss not in LOSSES:
        raise ValueError(f"fit.loss must be one of {list(LOSSES)}, got {loss!r}")
    if kinit not in ("map", "uniform"):
        raise ValueError(f"fit.knowledge_init must be map or uniform, got {kinit!r}")
    if filt not in FITTABLE:
        raise ValueError(f"filter={filt} has nothing to fit; fit takes filter=factored or filter=projected")
    if kinit == "uniform" and f.knowledge == "counts":
        raise ValueError("fit.knowledge_init=uniform and fit.knowledge=counts are two initial knowledges; pick one")
    if filt == "projected":
        if f.knowledge == "counts":
            raise ValueError("fit.knowledge=counts is for the factored filter (filter=factored)")
        if f.learn.get("transitions", False):
            raise ValueError("fit.learn.transitions is for the factored filter; the projected "
                             "filter's dynamics are the map's (model §3b)")
        if not f.learn.get("knowledge", False):
            raise ValueError("nothing to fit: filter=projected learns its knowledge K only "
                             "(fit.learn.knowledge=true)")
    elif cfg.method.get("transform") is not None:
        raise ValueError(f"method {cfg.method.name!r} has no parameters to fit (it is not a factored method)")
    h = f.get("heldout") or {}
    n = h.get("num_envs", 0)
    if not (isinstance(n, int) and n >= 0):
        raise ValueError(f"fit.heldout.num_envs must be an integer >= 0 (0: no held-out score), got {n!r}")
    checked["heldout"] = n
    if n:
        checked["heldout_steps"] = positive_int("fit.heldout.steps", h.get("steps"))
    checked.update(loss=loss, knowledge_init=kinit, filter=filt)
    return checked


def _load_data(path, sizes, require_state: bool = True):
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"fit.data: no trajectories file at {path}")
    try:
        # Plain tensors and containers only (as fit writes them): opening a file runs no code.
        data = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:
        raise ValueError(f"fit.data: {path} is not a readable trajectories file: {e}") from None
    return check_recording(data, sizes, where=f"fit.data {path}", require_state=require_state)


# ---------------------------------------------------------------------- models and outputs
def _projected_filter(cfg, fetch_map, knowledge_init: str, learnable: bool) -> GridProjectedFilter:
    p = cfg.fit.get("projected") or {}
    sweeps = cfg.filter.get("sweeps", 1)
    try:
        return GridProjectedFilter.from_map(fetch_map, knowledge=knowledge_init, learnable_knowledge=learnable,
                                        smoothing=float(p.get("smoothing", 1e-3)), sweeps=sweeps)
    except ValueError as e:
        raise ValueError(f"fit.projected: {e}") from None


def _method_config(cfg: DictConfig, name: str, filter: str = "factored") -> DictConfig:
    """``cfg`` with ``method=<name>`` and ``filter=<filter>`` (conf/method, conf/filter)."""
    c = cfg.copy()
    OmegaConf.set_struct(c, False)
    c.method = OmegaConf.load(CONF_DIR / "method" / f"{name}.yaml")
    c.filter = OmegaConf.load(CONF_DIR / "filter" / f"{filter}.yaml")
    return c


def save_knowledge(path: Path, pf: GridProjectedFilter, fetch_map: FetchMap, info: dict | None = None) -> None:
    """``knowledge.pt``: the projected filter's ``K`` ``(M_x, M_y, M_l)`` float64, its
    ``P(wall)`` per cell ``(M_x, M_y)`` (``1 - Σ_l K``, clipped at 0), the map's ``K`` and
    ``sizes``; plain tensors and containers (``torch.load(path, weights_only=True)``)."""
    with torch.no_grad():
        K = pf.knowledge().detach().double().cpu()
    data = {"K": K, "wall": (1.0 - K.sum(-1)).clamp_min(0.0), "map_K": map_knowledge(fetch_map),
            "sizes": dict(zip(ATTRIBUTES, fetch_map.sizes)), "info": dict(info or {})}
    atomic_write(path, lambda fh: torch.save(data, fh))


def fit(cfg: DictConfig, out: Path | None = None) -> dict:
    """Record (or load) trajectories, fit, and write the run's outputs; returns ``fit.json``'s
    content (its ``val_nll`` is the best validation loss, nats per step: the true-state NLL
    for ``fit.loss=state``, the observation NLL for ``fit.loss=observation``).

    Everything is validated and the data recorded before the first file is written, so a bad
    input leaves an existing run dir as it was.
    """
    checked = _validate(cfg)
    if cfg.get("num_threads"):
        torch.set_num_threads(positive_int("num_threads", cfg.num_threads))
    f = cfg.fit
    loss, filt, kinit = checked["loss"], checked["filter"], checked["knowledge_init"]
    fetch_map = grid.fetch_map(cfg.env)
    sizes = dict(zip(ATTRIBUTES, fetch_map.sizes))
    dtype = torch.float64 if cfg.get("dtype", "float32") == "float64" else torch.float32
    learn = {k: bool(f.learn.get(k, False)) for k in ("revision", "knowledge", "transitions")}
    if filt == "projected":
        learn.update(revision=False, transitions=False)
        transform = _projected_filter(cfg, fetch_map, kinit, learnable=True)
    else:
        transform = make_belief_transform(
            cfg, fetch_map, learn_revision=learn["revision"], learn_knowledge=learn["knowledge"],
            learn_transitions=learn["transitions"],
        )
        if kinit == "uniform":
            u = transform.update
            transform = BeliefTransform(BeliefUpdate(u.filter, u.revision, bias=uniform_knowledge(
                fetch_map, learn["knowledge"]), init=u.init, dtype=u.dtype))
    params = [p for p in transform.parameters() if p.requires_grad]
    if not params and f.knowledge != "counts":
        raise ValueError(
            f"nothing to fit: method {cfg.method.name!r} with fit.learn={dict(learn)} has no trainable "
            "parameters (fit.knowledge=counts estimates the knowledge without gradients)"
        )
    t0 = time.perf_counter()
    rec_cfg, start, env_overrides = cfg, f.start, {}
    if loss == "observation":
        obs_node = f.get("observation") or {}
        start = obs_node.get("start", start)
        if obs_node.get("env"):
            env_overrides = OmegaConf.to_container(obs_node.env, resolve=True)
            rec_cfg = OmegaConf.merge(cfg, {"env": env_overrides})
    if f.get("data"):
        data = _load_data(f.data, sizes, require_state=loss == "state")
    else:
        data = record(rec_cfg, checked["num_envs"], checked["steps"], int(f.seed), start)
    heldout = None
    if checked["heldout"]:
        h = f.heldout
        heldout = record(cfg, checked["heldout"], checked["heldout_steps"], int(f.seed) + int(h.seed_offset),
                         h.get("start", "hall"))
    record_time = time.perf_counter() - t0
    # A diagnostic of the recording only (written to knowledge.json, never fitted on).
    knowledge_report = (compare_knowledge(data["state"], fetch_map, int(f.min_row_samples))
                        if "state" in data.keys() else None)
    if loss == "observation":
        # From here on the fit cannot read the true state: it is not in the data.
        data = data.exclude("state")
    train_data, val_data = split_streams(data, f.val_fraction)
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
    projected = filt == "projected"
    # The factored filter's state loss keeps its original recursion (the same numbers as ever).
    rollout = None if (loss == "state" and not projected) else rollout_fn(transform, dtype)

    def val_loss():
        if rollout is None:
            return evaluate_nll(transform, val_data, floor)
        ev = evaluate(transform, val_data, floor, dtype)
        return ev["nll"] if loss == "state" else ev["obs_nll"]

    def values():
        return {} if projected else revision_values(transform.revision)

    label = cfg.method.name if not projected else "projected"
    # With nothing trainable (knowledge from counts only) the loop is skipped: zero epochs.
    optimizer = torch.optim.Adam(params, lr=float(f.lr)) if params else None
    initial_val = val_loss()
    best = {"val_nll": initial_val, "epoch": 0, "state": copy.deepcopy(transform.state_dict())}
    history = [{"epoch": 0, "train_nll": None, "val_nll": initial_val, **values()}]
    log.info("fit %s (%s filter, %s loss, knowledge from %s) on %d train / %d val streams x %d steps; "
             "initial val NLL %.4f", label, filt, loss, kinit if kinit == "uniform" else f.knowledge,
             train_data.batch_size[0], val_data.batch_size[0], data.batch_size[1], initial_val)
    bar = tqdm(range(1, (checked["max_epochs"] if params else 0) + 1), desc=f"fit {label}", unit="epoch",
               disable=not f.get("progress", True))
    t1 = time.perf_counter()
    stale = 0
    for epoch in bar:
        train_nll = train_epoch(transform, train_data, checked["window"], optimizer, floor, loss, rollout)
        val_nll = val_loss()
        history.append({"epoch": epoch, "train_nll": train_nll, "val_nll": val_nll, **values()})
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
        "method": None if projected else cfg.method.name,
        "filter": filt,
        "loss": loss,
        "val_nll": best["val_nll"],
        "initial_val_nll": initial_val,
        "best_epoch": best["epoch"],
        "epochs": len(history) - 1,
        "learn": learn,
        "knowledge_init": "uniform" if kinit == "uniform" else f.knowledge,
        "fitted": values(),
        "train_streams": train_data.batch_size[0],
        "val_streams": val_data.batch_size[0],
        "steps_per_stream": data.batch_size[1],
        "recording": {"start": start, "env_overrides": env_overrides,
                      "behaviour": OmegaConf.to_container(f.behaviour, resolve=True)},
        "record_time_s": round(record_time, 3),
        "fit_time_s": round(fit_time, 3),
    }
    if heldout is not None:
        t2 = time.perf_counter()
        ev = evaluate(transform, heldout, floor, dtype)
        result.update(heldout_state_nll=ev["nll"], heldout_obs_nll=ev["obs_nll"],
                      heldout={"streams": heldout.batch_size[0], "steps": heldout.batch_size[1],
                               "seed": int(f.seed) + int(f.heldout.seed_offset),
                               "start": f.heldout.get("start", "hall"), **ev})
        if f.heldout.get("references", True):
            # The same streams under the map's knowledge: the bars an observation fit is read against.
            refs = {"factored/normal": make_belief_transform(_method_config(cfg, "normal"), fetch_map),
                    "projected/map": _projected_filter(cfg, fetch_map, "map", learnable=False)}
            result["heldout_references"] = {k: evaluate(m, heldout, floor, dtype) for k, m in refs.items()}
        result["heldout_time_s"] = round(time.perf_counter() - t2, 3)
    result["history"] = history
    info = {k: v for k, v in result.items() if k != "history"}
    if projected:
        save_knowledge(out / "knowledge.pt", transform, fetch_map, info={k: info[k] for k in (
            "filter", "loss", "knowledge_init", "val_nll", "best_epoch")})
        from dbelief.domains.fetch.viz import save_knowledge_png

        save_knowledge_png(out / "knowledge.png", fetch_map, transform.knowledge().detach(),
                           title=f"learned K ({loss} loss, from {kinit})")
    else:
        T = transform.filter.transitions() if learn["transitions"] else None
        save_params(out / "params.pt", method=cfg.method.name, revision=transform.revision,
                    knowledge=transform.knowledge, sizes=sizes, transitions=T, info=info)
    write_json(out / "fit.json", result)
    if knowledge_report is not None:
        write_json(out / "knowledge.json", knowledge_report)
    log.info("best val NLL %.4f at epoch %d (from %.4f); fitted %s; outputs in %s",
             best["val_nll"], best["epoch"], initial_val, fitted_line(result), out)
    if heldout is not None:
        log.info("held-out: true-state NLL %.4f, observation NLL %.4f per step", result["heldout_state_nll"],
                 result["heldout_obs_nll"])
    if knowledge_report is not None:
        log.info("knowledge from %d visited states vs the map's: max row TV %.4f (visit counts), %.4f "
                 "(distinct states), rows with >= %d samples", knowledge_report["states"],
                 knowledge_report["visits"]["max_tv"], knowledge_report["distinct"]["max_tv"],
                 knowledge_report["min_row_samples"])
    return result


def main() -> float:
    """``python -m dbelief.fit``: a user's mistake is one line on stderr and exit status 1."""
    return run_command(_main, "dbelief.fit")


def fitted_line(result: dict) -> str:
    """What a fit fitted, for its log line: the revision's values (``beta=0.31, r=1.2``), or,
    for the projected filter (whose revision is not fitted), its knowledge ``K``."""
    if result.get("filter") == "projected":
        return "the projected filter's knowledge K (knowledge.pt)"
    values = result.get("fitted") or {}
    if not values:
        return "no revision values (the knowledge only)"
    return ", ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in values.items())


@hydra.main(version_base="1.3", config_path=str(CONF_DIR), config_name="fit")
@job
def _main(cfg: DictConfig) -> float:
    return fit(cfg)["val_nll"]


if __name__ == "__main__":
    main()

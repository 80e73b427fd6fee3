"""Belief quality of every filter × method on the same held-out trajectories:
``python -m dbelief.belief_eval``.

One recording of the behaviour policy of ``fit.behaviour`` (seeded by ``seed +
belief_eval.seed_offset``, disjoint from the fit's) is filtered offline by every filter in
``belief_eval.filters`` (model §3 factored, §3b projected, §3c exact) with every method in
``belief_eval.methods`` (model §6, the fitted ``learned`` one included; the exact filter takes
only ``normal``), so all see the same seeds, actions and observations. For each: the mean NLL of
the true ``x, y, l`` (nats per step, summed over the three attributes), the Brier score, top-1
accuracy and the expected calibration error (:func:`~dbelief.rl.trajectories.belief_metrics`).
Writes into the run dir: ``belief_eval.json`` (``{"<filter>/<method>": {nll, brier, accuracy,
ece}}``), ``belief_eval.md`` (the table), ``belief_eval_details.json`` (per attribute,
reliability bins), ``reliability.png``, ``knowledge.json`` (co-occurrence knowledge of the
held-out states vs the map's) and, unless ``belief_eval.params`` is given, the ``fit/<filter>``
run of the learned method, fitted for each filter on which it is evaluated.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path

import hydra
import torch
from omegaconf import DictConfig, OmegaConf

from dbelief.runtime.errors import job, run_command
from dbelief.runtime.paths import CONF_DIR
from dbelief.rl.builders import make_belief_transform
from dbelief.cli.fit import fit, record
from dbelief.rl.fitting import compare_knowledge
from dbelief.domains.fetch import grid
from dbelief.rl.trajectories import belief_metrics, belief_rollout
from dbelief._files import atomic_write, write_json
from dbelief.runtime.rundir import run_dir

log = logging.getLogger("dbelief.cli.belief_eval")

__all__ = ["belief_eval", "method_config", "filter_config", "markdown_table"]

CONF = CONF_DIR
METRICS = ("nll", "brier", "accuracy", "ece")


def _group_config(group: str, key: str, name: str) -> DictConfig:
    path = CONF / group / f"{name}.yaml"
    if not path.is_file():
        known = sorted(p.stem for p in (CONF / group).glob("*.yaml"))
        raise ValueError(f"belief_eval.{key}: unknown {group} {name!r} (known: {known})")
    return OmegaConf.load(path)


def method_config(name: str) -> DictConfig:
    """The config of ``conf/method/<name>.yaml``."""
    return _group_config("method", "methods", name)


def filter_config(name: str) -> DictConfig:
    """The config of ``conf/filter/<name>.yaml``."""
    return _group_config("filter", "filters", name)


def _override_revision(method: DictConfig, overrides: dict) -> None:
    """Replace the revision's ``beta``/``r`` (Eq. 7, model §6) by ``belief_eval.revision``'s
    values where the method's revision takes them (``normal`` and ``bias_init`` have none). A
    fitted ``learned`` method keeps its own: its values come from its params file."""
    rev = method.get("revision")
    for key, value in overrides.items():
        if rev is not None and key in rev:
            rev[key] = float(value)


def markdown_table(results: dict, header: str = "") -> str:
    lines = [header, ""] if header else []
    lines += [
        "| filter/method | NLL (nats/step) | NLL x | NLL y | NLL l | Brier | top-1 accuracy | ECE |",
        "| --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for name, r in results.items():
        pa = r["per_attribute"]
        lines.append(
            f"| {name} | {r['nll']:.4f} | {pa['x']['nll']:.4f} | {pa['y']['nll']:.4f} | "
            f"{pa['l']['nll']:.4f} | {r['brier']:.4f} | {r['accuracy']:.4f} | {r['ece']:.4f} |"
        )
    return "\n".join(lines) + "\n"


def reliability_plot(path: Path, results: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.5, 5))
    ax.plot([0, 1], [0, 1], color="0.6", lw=1, ls="--", label="calibrated")
    for name, r in results.items():
        bins = [b for b in r["reliability"] if b["count"] > 0]
        ax.plot([b["confidence"] for b in bins], [b["accuracy"] for b in bins], marker="o", ms=3,
                label=f"{name} (ECE {r['ece']:.3f})")
    ax.set_xlabel("top-1 confidence")
    ax.set_ylabel("accuracy")
    ax.set_title("Reliability of the beliefs of x, y, l (held-out)")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1)
    ax.legend(fontsize=7, loc="upper left")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def belief_eval(cfg: DictConfig, out: Path | None = None) -> dict:
    """Evaluate every method's belief on one held-out recording; returns ``belief_eval.json``'s
    content. Every method config (and the params file) is checked before anything is run."""
    if cfg.get("num_threads"):
        torch.set_num_threads(int(cfg.num_threads))
    be = cfg.belief_eval
    methods, filters = list(be.methods), list(be.filters)
    if not methods or not filters:
        raise ValueError("belief_eval.methods and belief_eval.filters must not be empty")
    for key in ("num_envs", "steps", "bins"):
        if not (isinstance(be[key], int) and be[key] >= 1):
            raise ValueError(f"belief_eval.{key} must be an integer >= 1, got {be[key]!r}")
    overrides = {k: v for k, v in (be.get("revision") or {}).items() if v is not None}
    fetch_map = grid.fetch_map(cfg.env)
    configs = {}
    for fname in filters:
        fnode = filter_config(fname)
        for name in methods:
            if fnode.name == "exact" and name != "normal":
                continue   # the exact filter takes no revision (model §3c)
            mcfg = cfg.copy()
            OmegaConf.set_struct(mcfg, False)
            mcfg.filter = fnode
            mcfg.method = method_config(name)
            if name == "learned":
                mcfg.method.params = be.params
            else:
                _override_revision(mcfg.method, overrides)
            configs[f"{fname}/{name}"] = mcfg
    learned = [k for k in configs if k.endswith("/learned")]
    params_needed = bool(learned) and not be.get("params")
    if not params_needed:
        # Built now so that a bad params file fails before the recording and any output.
        transforms = {n: make_belief_transform(c, fetch_map) for n, c in configs.items()}
    out = Path(out) if out is not None else run_dir(cfg)
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    fit_results = {}
    if params_needed:
        # The learned parameters are fitted for the filter they run on (model §3d).
        for key in learned:
            fname = key.split("/")[0]
            log.info("fitting the learned method on filter=%s first (belief_eval.params is null)", fname)
            fcfg = cfg.copy()
            OmegaConf.set_struct(fcfg, False)
            fcfg.filter = configs[key].filter
            fit_results[fname] = fit(fcfg, out=out / "fit" / fname)
            if fname == "projected":
                # The projected filter's fit learns its K (model §3d), not a revision.
                configs[key].filter.knowledge = str(out / "fit" / fname / "knowledge.pt")
                configs[key].method = method_config("normal")
            else:
                configs[key].method.params = str(out / "fit" / fname / "params.pt")
    if be.get("observation_fit") and "projected" in filters:
        # K learned from actions and observations alone, from no knowledge (model §3d).
        log.info("fitting K from observations alone (fit.loss=observation fit.knowledge_init=uniform)")
        fcfg = cfg.copy()
        OmegaConf.set_struct(fcfg, False)
        fcfg.filter = filter_config("projected")
        fcfg.fit.loss, fcfg.fit.knowledge_init = "observation", "uniform"
        fit_results["projected_observation"] = fit(fcfg, out=out / "fit" / "projected_observation")
        ocfg = cfg.copy()
        OmegaConf.set_struct(ocfg, False)
        ocfg.filter = filter_config("projected")
        ocfg.filter.knowledge = str(out / "fit" / "projected_observation" / "knowledge.pt")
        ocfg.method = method_config("normal")
        configs["projected/observation_fit"] = ocfg
    if params_needed or be.get("observation_fit"):
        transforms = {n: make_belief_transform(c, fetch_map) for n, c in configs.items()}
    seed = int(cfg.seed) + int(be.seed_offset)
    data = record(cfg, int(be.num_envs), int(be.steps), seed, cfg.fit.start)
    floor = float(cfg.fit.prob_floor)
    results, timings = {}, {}
    for name, transform in transforms.items():
        t0 = time.perf_counter()
        with torch.no_grad():
            marg, _ = belief_rollout(transform, data)
        results[name] = belief_metrics(marg, data["state"], floor=floor, bins=int(be.bins))
        timings[name] = round(time.perf_counter() - t0, 3)
        log.info("%-22s NLL %.4f  Brier %.4f  accuracy %.4f  ECE %.4f", name, results[name]["nll"],
                 results[name]["brier"], results[name]["accuracy"], results[name]["ece"])
    wall = time.perf_counter() - t_start
    summary = {n: {k: r[k] for k in METRICS} for n, r in results.items()}
    beh = cfg.fit.behaviour
    header = (
        f"Belief quality on {int(be.num_envs)} held-out streams x {int(be.steps)} steps "
        f"({int(be.num_envs) * int(be.steps)} scored steps; seed {seed}; behaviour "
        f"{beh.policy} with epsilon {beh.epsilon}; start {cfg.fit.start}). NLL: mean over steps of "
        f"-sum over x, y, l of log b(true value), probabilities floored at {floor:g}; Brier and "
        f"accuracy averaged over x, y, l; ECE of the top-1 confidence in {int(be.bins)} bins."
    )
    write_json(out / "belief_eval.json", summary)
    write_json(out / "belief_eval_details.json", {
        "results": results, "seconds_per_method": timings, "wall_time_s": round(wall, 3),
        "learned_params": {k: configs[k].method.params for k in learned},
        "fit": {f: {k: v for k, v in r.items() if k != "history"} for f, r in fit_results.items()},
    })
    atomic_write(out / "belief_eval.md", lambda fh: fh.write(markdown_table(results, header).encode()))
    reliability_plot(out / "reliability.png", results)
    write_json(out / "knowledge.json", compare_knowledge(data["state"], fetch_map, int(cfg.fit.min_row_samples)))
    log.info("wrote %s (wall time %.1f s)", out / "belief_eval.json", wall)
    return summary


def main() -> float:
    """``python -m dbelief.belief_eval``: a user's mistake is one line on stderr and exit status 1."""
    return run_command(_main, "dbelief.belief_eval")


@hydra.main(version_base="1.3", config_path=str(CONF_DIR), config_name="belief_eval")
@job
def _main(cfg: DictConfig) -> float:
    summary = belief_eval(cfg)
    return min(r["nll"] for r in summary.values())


if __name__ == "__main__":
    main()

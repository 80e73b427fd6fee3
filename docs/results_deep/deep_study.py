"""The deep-RL study of docs/results_deep.md: DQN on the factored, projected and exact beliefs,
DRQN on the raw observations and on the projected belief, and DQN with the projected filter's
``K`` learned by the TD loss from uniform (docs/model.md §7b-§7d), on the fetch task.

Every row is ``python -m dbelief.train method=normal train.num_envs=64 seed=S <the row's
overrides> train.episodes=E`` (``ROWS``), for seeds 0, 1, 2; ``E`` is the default DQN job's
6,000 episodes times the budget (1, 3 or 10). The runs go to ``outputs/deep/<row>_x<budget>_s<seed>``
and one command runs one of them (``--row R --budget X --seed S``), so they can be spread over
machines; ``--collect`` reads every finished run dir into ``docs/results_deep/deep.json`` and
``--table`` prints the markdown table and draws ``learning_curves.png`` from that file.

"Env steps to 95 % success" is the env steps at the first metrics row (every 500 training
episodes) whose own training episodes (ε-greedy, demonstrations apart) succeed at least 95 % of
the time; "never" where no row does. Success and return are the greedy evaluation's (1,000
episodes from the hall, ``eval.json``).

Run from the repository root, e.g. ``python docs/results_deep/deep_study.py --row dqn_projected
--seed 0``, then ``python docs/results_deep/deep_study.py --collect --table``.
"""

from __future__ import annotations

import argparse
import csv
import json
import statistics
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
OUT = Path("outputs/deep")
DATA = HERE / "deep.json"
SEEDS = (0, 1, 2)
EPISODES = 6000  # the default DQN job's (conf/learner/dqn.yaml train_episodes)
BASE = ["method=normal", "train.num_envs=64", "train.progress=false"]

#: row name -> (label in the table, overrides)
ROWS = {
    "dqn_factored": ("DQN on the factored belief", ["learner=dqn", "filter=factored"]),
    "dqn_projected": ("DQN on the projected belief", ["learner=dqn", "filter=projected"]),
    "dqn_exact": ("DQN on the exact belief", ["learner=dqn", "filter=exact"]),
    "drqn_none": ("DRQN on raw observations (`filter=none`)", ["learner=drqn", "filter=none"]),
    "drqn_projected": ("DRQN on the projected belief", ["learner=drqn", "filter=projected"]),
    "dqn_td_k": ("DQN, projected filter with K learned by the TD loss from uniform",
                 ["learner=dqn", "filter=projected", "filter.knowledge=uniform",
                  "learner.train_belief=true"]),
}
CEILING = 81.08  # the fully observable optimum (QMDP on the true state, README)


def run_dir(row: str, budget: int, seed: int) -> Path:
    return OUT / f"{row}_x{budget}_s{seed}"


def command(row: str, budget: int, seed: int) -> list[str]:
    return [sys.executable, "-m", "dbelief.train", *BASE, *ROWS[row][1], f"seed={seed}",
            f"train.episodes={EPISODES * budget}", f"output_dir={run_dir(row, budget, seed)}"]


def steps_to(rows: list[dict], level: float = 0.95) -> int | None:
    """The env steps of the first metrics row whose own training success reaches ``level``."""
    for r in rows:
        s = r.get("success_rate")
        if s not in (None, "") and float(s) >= level:
            return int(r["env_steps"])
    return None


def read_run(d: Path) -> dict | None:
    record = d / "eval.json"
    if not record.is_file():
        return None
    ev = json.loads(record.read_text())
    timing = json.loads((d / "timing.json").read_text()) if (d / "timing.json").is_file() else {}
    rows = list(csv.DictReader(open(d / "metrics.csv"))) if (d / "metrics.csv").is_file() else []
    # rows where only demonstrations ended have no success rate of the learner's own (nan)
    curve = [(int(r["env_steps"]), float(r["success_rate"])) for r in rows
             if r.get("success_rate") not in (None, "", "nan")]
    return {"success": ev["success_rate"], "return": ev["mean_return"],
            "env_steps": ev["train_env_steps"], "steps_to_95": steps_to(rows),
            "best_training_success": max((y for _, y in curve), default=None),
            "wall_s": timing.get("train_time_s"), "curve": curve}


def collect() -> dict:
    data = {}
    for row in ROWS:
        for d in sorted(OUT.glob(f"{row}_x*_s*")):
            budget = int(d.name[len(row) + 2:].split("_s")[0])
            run = read_run(d)
            if run is not None:
                data.setdefault(row, {}).setdefault(str(budget), {})[d.name.rsplit("_s", 1)[1]] = run
    DATA.write_text(json.dumps(data, indent=1) + "\n")
    return data


def _mean_sem(xs):
    m = statistics.fmean(xs)
    return m, (statistics.stdev(xs) / len(xs) ** 0.5 if len(xs) > 1 else 0.0)


def table(data: dict) -> str:
    """The markdown table: one line per row and budget, mean ± SEM over the seeds run."""
    lines = ["| learner / input | budget | seeds | success | return | env steps to 95 % success | wall time per run |",
             "|---|---|---|---|---|---|---|"]
    for row, (label, _) in ROWS.items():
        for budget, runs in sorted(data.get(row, {}).items(), key=lambda kv: int(kv[0])):
            rs = list(runs.values())
            s, ss = _mean_sem([100 * r["success"] for r in rs])
            g, sg = _mean_sem([r["return"] for r in rs])
            reached = [r["steps_to_95"] for r in rs]
            hit = [x for x in reached if x is not None]
            best = max((r.get("best_training_success") or 0.0) for r in rs)
            steps = (f"never (best row {100 * best:.0f} %)" if not hit else
                     f"{statistics.median(hit) / 1e3:,.0f} k" + ("" if len(hit) == len(rs) else f" ({len(hit)} of {len(rs)})"))
            walls = [r["wall_s"] for r in rs if r["wall_s"]]
            wall = f"{statistics.fmean(walls) / 60:.1f} min" if walls else ""
            lines.append(f"| {label} | {budget}× | {len(rs)} | {s:.1f} % ± {ss:.1f} | {g:.2f} ± {sg:.2f} | {steps} | {wall} |")
    lines.append(f"| fully observable optimum (the ceiling) | | | 100 % | {CEILING:.2f} | | |")
    return "\n".join(lines)


def curves(data: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 4.5), dpi=110)
    for i, (row, (label, _)) in enumerate(ROWS.items()):
        for budget, runs in sorted(data.get(row, {}).items(), key=lambda kv: int(kv[0])):
            for k, r in enumerate(runs.values()):
                xs, ys = zip(*r["curve"]) if r["curve"] else ((), ())
                ax.plot([x / 1e3 for x in xs], [100 * y for y in ys], color=f"C{i}", alpha=0.8,
                        lw=1.2, ls={"1": "-", "3": "--"}.get(budget, ":"),
                        label=f"{label.replace('`', '')} ({budget}×)" if k == 0 else None)
    ax.axhline(95, color="grey", lw=0.8, ls=":")
    ax.set_xlabel("env steps (thousands)")
    ax.set_ylabel("training episodes that succeed (%)")
    ax.set_ylim(-2, 102)
    ax.legend(fontsize=7, loc="lower right")
    ax.set_title("fetch task, method=normal: success of the training episodes, every 500 episodes")
    fig.tight_layout()
    fig.savefig(path)


def learned_k(run: Path):
    """``K(x, y, l)`` ``(M_x, M_y, M_l)`` that a ``dqn_td_k`` run's TD loss learned, from its
    checkpoint (the learner keeps the filter's state, docs/model.md §7d)."""
    import torch

    from dbelief.runtime.checkpoint import load_checkpoint

    state = load_checkpoint(run / "checkpoint.pt")["learner"]["belief"]
    logits = next(v for k, v in state.items() if k.endswith("K_logits"))
    return torch.softmax(logits.double(), -1)[..., :-1]


def k_picture(runs: list[Path], fit: Path | None, path: Path) -> None:
    """The map's ``K``, the observation fit's (``fit``: a ``dbelief.fit`` run dir with
    ``knowledge.pt``) and each TD-learned ``K``, drawn as docs/observation_fit draws them."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import torch
    from omegaconf import OmegaConf

    from dbelief.domains.fetch import FetchEnv
    from dbelief.domains.fetch.projected import map_knowledge
    from dbelief.domains.fetch.viz import area_tints, knowledge_rgb
    from dbelief.runtime.paths import CONF_DIR

    fetch_map = FetchEnv(**OmegaConf.load(CONF_DIR / "env" / "fetch.yaml"), batch_size=[1], seed=0).map
    panels = [("the map's K", map_knowledge(fetch_map))]
    if fit is not None and (fit / "knowledge.pt").is_file():
        panels.append(("K fitted to observations (dbelief.fit)",
                       torch.load(fit / "knowledge.pt", weights_only=True)["K"]))
    panels += [(f"K learned by the TD loss, seed {r.name.rsplit('_s', 1)[1]}", learned_k(r)) for r in runs]
    tints = area_tints(fetch_map)
    fig, axes = plt.subplots(1, len(panels), figsize=(3.2 * len(panels), 3.6))
    for ax, (name, k) in zip(axes, panels):
        ax.imshow(knowledge_rgb(k, tints), interpolation="nearest")
        ax.set_title(name, fontsize=8)
        ax.set_xticks([]), ax.set_yticks([])
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def k_quality(ks: dict[str, Path]) -> dict:
    """Belief quality (NLL of the true ``x, y, l`` per step, top-1 accuracy) of the projected
    filter with each knowledge file of ``ks`` (name -> a ``knowledge.pt``; ``"map"``: the map's
    own), on belief_eval's held-out streams (500 x 200 steps from the hall, seed 1,000,003),
    as ``python -m dbelief.belief_eval`` scores them."""
    import torch
    from hydra import compose, initialize_config_dir

    from dbelief.cli.fit import record
    from dbelief.domains.fetch import FetchEnv
    from dbelief.rl.builders import make_belief_transform
    from dbelief.rl.trajectories import belief_metrics, belief_rollout
    from dbelief.runtime.paths import CONF_DIR

    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        cfg = compose("belief_eval", overrides=["filter=projected", "method=normal"])
    be = cfg.belief_eval
    data = record(cfg, int(be.num_envs), int(be.steps), int(cfg.seed) + int(be.seed_offset), cfg.fit.start)
    fetch_map = FetchEnv(**cfg.env, batch_size=[1], seed=0).map
    out = {}
    for name, path in ks.items():
        c = cfg.copy()
        c.filter.knowledge = "map" if path == "map" else str(path)
        with torch.no_grad():
            marg, _ = belief_rollout(make_belief_transform(c, fetch_map), data)
        m = belief_metrics(marg, data["state"], floor=float(cfg.fit.prob_floor), bins=int(be.bins))
        out[name] = {"nll": round(m["nll"], 4), "accuracy": round(m["accuracy"], 4)}
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--row", choices=sorted(ROWS))
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--budget", type=int, default=1, choices=(1, 3, 10))
    p.add_argument("--collect", action="store_true")
    p.add_argument("--table", action="store_true")
    p.add_argument("--k-picture", metavar="FIT_DIR", nargs="?", const="", default=None,
                   help="draw knowledge.png: the map's K, the fit's (FIT_DIR) and the TD-learned ones")
    a = p.parse_args()
    if a.row:
        subprocess.run(command(a.row, a.budget, a.seed), check=True)
    data = collect() if a.collect else (json.loads(DATA.read_text()) if DATA.is_file() else {})
    if a.table:
        print(table(data))
        curves(data, HERE / "learning_curves.png")
    if a.k_picture is not None:
        import torch

        runs = sorted(d for d in OUT.glob("dqn_td_k_x1_s*") if (d / "eval.json").is_file())
        fit = Path(a.k_picture) if a.k_picture else None
        k_picture(runs, fit, HERE / "knowledge.png")
        ks = {"map": "map", **({"observation fit": fit / "knowledge.pt"} if fit else {})}
        for r in runs:
            path = OUT / f"{r.name}_knowledge.pt"
            torch.save({"K": learned_k(r).float()}, path)
            ks[f"TD loss, seed {r.name.rsplit('_s', 1)[1]}"] = path
        quality = k_quality(ks)
        (HERE / "knowledge_quality.json").write_text(json.dumps(quality, indent=1) + "\n")
        for name, q in quality.items():
            print(f"| projected filter, K: {name} | {q['nll']:.4f} | {q['accuracy']:.3f} |")


if __name__ == "__main__":
    main()

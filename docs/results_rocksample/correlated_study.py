"""The correlated-rocks study of docs/results_rocksample.md: on RS(7,8) with correlation
``c`` = 0.5, 0.75, 0.9, 1.0 (docs/model.md, "Correlated rocks"), the NLL of the true rocks
under the factored filter with each of the paper's five methods, the projected filter with the
lift of the pairwise knowledge (IPF sweeps 1 and 20) and the exact mixture filter.

All beliefs are scored on the same streams: ``--envs`` RockSample envs stepped ``--steps``
times by uniformly random actions (the policy's own generator, seed 0; the env's seed 1,000,003,
so every filter sees the same actions, observations and rocks; episodes that end restart).
NLL: the mean over steps of ``Σ_i -log b_i(r_i)``, nats per step summed over the 8 rocks, in
float64 (a belief of 0 on the true value is clamped at 1e-12). The exact filter starts from
the mixture prior (``method.init=start``), the others from 1/2 per rock.

QMDP's discounted return (1,000 greedy episodes, seed 0) on the factored belief with ``normal``
and ``proposed``, the projected and the exact filter at each ``c`` asks whether a better belief
raises the return (``--returns``).

DQN's discounted return on the factored belief (under ``normal`` and the paper's ``proposed``)
and the exact one is read from runs made by their own commands (``--dqn DIR [DIR ...]``:
``DIR/c<c>_<belief>_s<seed>/eval.json``, belief ``factored``, ``proposed`` or ``exact``;
docs/results_rocksample.md gives the commands), into ``correlated_dqn.json``, a row for each
``c`` and each ``learner.demo_margin_over`` the runs were made with (their ``config.yaml``).

Run from the repository root: ``python docs/results_rocksample/correlated_study.py`` (the NLL;
``--envs 100`` for the published table), ``... --returns`` and ``... --dqn DIR``; they write
``correlated_nll.json``, ``correlated_qmdp.json`` and ``correlated_dqn.json`` beside this script
and print the rows.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time
from pathlib import Path

import torch
from hydra import compose, initialize_config_dir

from dbelief.rl.builders import make_env
from dbelief.rl.rollout import RandomPolicy
from dbelief.runtime.paths import CONF_DIR

CORRELATIONS = (0.5, 0.75, 0.9, 1.0)
METHODS = ("normal", "bias_init", "bias_combine", "jeffrey", "proposed")
#: name -> overrides of each belief scored.
BELIEFS = {
    **{f"factored/{m}": ["filter=factored", f"method={m}"] for m in METHODS},
    "projected/normal (1 sweep)": ["filter=projected", "method=normal", "filter.sweeps=1"],
    "projected/normal": ["filter=projected", "method=normal", "filter.sweeps=20"],
    "exact/normal": ["filter=exact", "method=normal", "method.init=start"],
}


def compose_cfg(*overrides: str):
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        return compose("config", overrides=["env=rocksample", "env.instance=7_8", "dtype=float64", *overrides])


def nll(c: float, overrides: list[str], envs: int, steps: int) -> tuple[float, float]:
    """The mean NLL per step of the true rocks, and the step's cost in µs per env-step."""
    cfg = compose_cfg(f"env.correlation={c}", *overrides)
    env = make_env(cfg, envs, seed=1_000_003, return_state=True)
    k = env.base_env.rules.k
    policy = RandomPolicy(env.action_spec.space.n, torch.Generator().manual_seed(0))
    t0 = time.perf_counter()
    td = env.rollout(steps, policy, break_when_any_done=False)
    us = (time.perf_counter() - t0) / (steps * envs) * 1e6
    nxt = td["next"]
    total = torch.zeros(envs, steps, dtype=torch.float64)
    for i in range(k):
        b = nxt[f"belief_r{i}"].double()
        truth = nxt["state", f"r{i}"].long()
        total -= b.gather(-1, truth.unsqueeze(-1)).squeeze(-1).clamp_min(1e-12).log()
    return float(total.mean()), us


#: The beliefs whose QMDP return is measured at every c (--returns).
RETURN_BELIEFS = ("factored/normal", "factored/proposed", "projected/normal", "exact/normal")


def qmdp_return(c: float, name: str, out: Path) -> dict:
    """QMDP's discounted return on the belief ``name`` (1,000 greedy episodes, seed 0):
    ``python -m dbelief.train env=rocksample env.correlation=c learner=qmdp <belief's overrides>``."""
    d = out / f"qmdp_c{c}_{name.replace('/', '_').replace(' ', '_')}"
    if not (d / "eval.json").is_file():
        subprocess.run([sys.executable, "-m", "dbelief.train", "env=rocksample", "env.instance=7_8",
                        f"env.correlation={c}", "learner=qmdp", *BELIEFS[name], f"output_dir={d}",
                        "train.progress=false"], check=True, stdout=subprocess.DEVNULL)
    r = json.loads((d / "eval.json").read_text())
    return {"discounted": r["mean_discounted_return"], "discounted_sem": r["discounted_return_sem"]}


def table(record: dict) -> str:
    """The NLL table of docs/results_rocksample.md from ``correlated_nll.json``."""
    names = list(BELIEFS)
    head = "| c | " + " | ".join(names) + " | gap closed by projected |"
    lines = [head, "|" + "---|" * (len(names) + 2)]
    for c, row in record["results"].items():
        closed = row["projected/normal"]["gap_closed"]
        cells = [f"{row[n]['nll']:.4f}" for n in names]
        lines.append(f"| {c} | " + " | ".join(cells) + f" | {'—' if closed is None else f'{100 * closed:.1f} %'} |")
    return "\n".join(lines)


def qmdp_table(returns: dict) -> str:
    """QMDP's returns on each belief, from ``correlated_qmdp.json``."""
    lines = ["| c | QMDP discounted return on: " + " | ".join(RETURN_BELIEFS) + " |",
             "|" + "---|" * (len(RETURN_BELIEFS) + 1)]
    for c, row in returns.items():
        lines.append(f"| {c} | " + " | ".join(
            f"{row[n]['discounted']:.2f} ± {row[n]['discounted_sem']:.2f}" for n in RETURN_BELIEFS) + " |")
    return "\n".join(lines)


#: The beliefs DQN was trained on at each c (--dqn): the run dirs' names, and the belief each is.
DQN_FILTERS = ("factored", "bias_combine", "jeffrey", "proposed", "projected", "exact")
DQN_BELIEFS = {"factored": "factored/normal", "bias_combine": "factored/bias_combine",
               "jeffrey": "factored/jeffrey", "proposed": "factored/proposed",
               "projected": "projected/normal", "exact": "exact/normal"}


def margin_over(run: Path) -> str:
    """The run's ``learner.demo_margin_over`` (``shown`` where its config predates the key)."""
    for line in (run / "config.yaml").read_text().splitlines():
        if line.strip().startswith("demo_margin_over:"):
            return line.split(":", 1)[1].split("#")[0].strip()
    return "shown"


def dqn_returns(roots: list[Path]) -> dict:
    """``{c: {margin: {filter: {"per_seed": [...], "discounted", "discounted_sem"}}}}`` from the
    runs ``root/c<c>_<filter>_s<seed>/eval.json`` that exist in any of ``roots`` (c in
    CORRELATIONS), grouped by each run's ``learner.demo_margin_over``."""
    record = {}
    for c in CORRELATIONS:
        per_seed: dict = {}
        for root in roots:
            for f in DQN_FILTERS:
                for run in sorted(root.glob(f"c{c}_{f}_s*")):
                    if (run / "eval.json").is_file():
                        value = json.loads((run / "eval.json").read_text())["mean_discounted_return"]
                        per_seed.setdefault(margin_over(run), {}).setdefault(f, []).append(value)
        for over, by_filter in sorted(per_seed.items(), key=lambda kv: kv[0] != "shown"):
            record.setdefault(str(c), {})[over] = {
                f: {"per_seed": v, "discounted": statistics.fmean(v),
                    "discounted_sem": statistics.stdev(v) / len(v) ** 0.5 if len(v) > 1 else None}
                for f, v in by_filter.items()}
    return record


def dqn_table(record: dict) -> str:
    """DQN's returns on each belief, from ``correlated_dqn.json``: a row per ``c`` and margin."""
    lines = ["| c | margin over | DQN discounted return on: " + " | ".join(DQN_BELIEFS[f] for f in DQN_FILTERS)
             + " | per seed (" + " ; ".join(DQN_FILTERS) + ") |",
             "|" + "---|" * (len(DQN_FILTERS) + 3)]
    def cell(r: dict | None) -> str:
        if r is None:
            return "—"
        n = len(r["per_seed"])
        sem = "" if r["discounted_sem"] is None else f" ± {r['discounted_sem']:.2f}"
        return f"{r['discounted']:.2f}{sem} ({n} seed{'s' if n != 1 else ''})"

    for c, by_margin in record.items():
        for over, row in by_margin.items():
            cells = [cell(row.get(f)) for f in DQN_FILTERS]
            seeds = " ; ".join(" ".join(f"{v:.2f}" for v in row[f]["per_seed"]) if f in row else "—"
                               for f in DQN_FILTERS)
            lines.append(f"| {c} | {over} | " + " | ".join(cells) + f" | {seeds} |")
    return "\n".join(lines)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--envs", type=int, default=500)
    p.add_argument("--steps", type=int, default=200)
    p.add_argument("--out", type=Path, default=Path(__file__).with_name("correlated_nll.json"))
    p.add_argument("--returns", action="store_true",
                   help="measure QMDP's return on RETURN_BELIEFS instead (correlated_qmdp.json beside --out)")
    p.add_argument("--runs", type=Path, default=Path("outputs/rocksample"))
    p.add_argument("--dqn", type=Path, nargs="+", default=None,
                   help="read DQN's runs DIR/c<c>_<filter>_s<seed> (one or more DIRs) into correlated_dqn.json instead")
    args = p.parse_args()
    torch.set_num_threads(1)
    if args.dqn is not None:
        record = dqn_returns(args.dqn)
        args.out.with_name("correlated_dqn.json").write_text(json.dumps(record, indent=1) + "\n")
        print(dqn_table(record))
        return
    if args.returns:
        returns = {}
        for c in CORRELATIONS:
            returns[str(c)] = {n: qmdp_return(c, n, args.runs) for n in RETURN_BELIEFS}
            print(c, returns[str(c)], flush=True)
        args.out.with_name("correlated_qmdp.json").write_text(json.dumps(returns, indent=1) + "\n")
        return
    results = {}
    for c in CORRELATIONS:
        row = {}
        for name, overrides in BELIEFS.items():
            row[name] = dict(zip(("nll", "us_per_env_step"), nll(c, overrides, args.envs, args.steps)))
        gap = row["factored/normal"]["nll"] - row["exact/normal"]["nll"]
        for r in row.values():
            r["gap_closed"] = (row["factored/normal"]["nll"] - r["nll"]) / gap if gap > 1e-9 else None
        results[str(c)] = row
        print(c, {k: round(v["nll"], 4) for k, v in row.items()}, flush=True)
    record = {"instance": "7_8", "envs": args.envs, "steps": args.steps, "policy": "uniform random",
              "env_seed": 1_000_003, "results": results}
    args.out.write_text(json.dumps(record, indent=1) + "\n")
    print(table(record))


if __name__ == "__main__":
    main()

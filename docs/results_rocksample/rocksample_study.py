"""The RockSample table of docs/results_rocksample.md: random, QMDP and the env's throughput on
RS(7,8), RS(11,11) and RS(15,15) (docs/model.md §9), beside the published values.

For each instance:

- random: uniformly random actions, 1,000 episodes for each of the seeds 0, 1, 2 (the env's
  seed 1,000,003 + seed, as evaluation seeds are);
- QMDP: ``python -m dbelief.train env=rocksample env.instance=I learner=qmdp filter=factored
  method=normal seed=S`` for S = 0, 1, 2 (``--seeds``; 1,000 greedy episodes each; the factored belief is the
  exact one here, docs/model.md §9); and the same with ``learner.tie_break=information``;
- env-steps/s at B = 4,096, one thread: the env, the factored filter and random actions, as
  ``python -m dbelief.bench`` times a step (median of 5 repeats of 20 steps after 5 warm-up steps).

DQN on the belief is run by its own commands (docs/results_rocksample.md lists them) and its
``eval.json`` files are read from ``--dqn DIR`` where given: ``DIR/dqn_<instance>_s<seed>``
(``learner.demo_margin_over=best``), ``DIR/dqn_log_<instance>_s<seed>`` (that and
``learner.log_input=true``), ``DIR/dqn_info_<instance>_s<seed>``
(``learner.demo_tie_break=information``) and ``DIR/slb_<instance>_s<seed>`` (the first with
``learner.self_loop_backup=true``, docs/model.md §7e); and the first's ``selfloop.json``, its
re-evaluation with the self-loop backup (``python -m dbelief.evaluate RUN
+learner.self_loop_backup=true --out selfloop.json``); and ``DIR/sel_<instance>_s<seed>`` (the
first with ``learner.self_loop_backup=greedy train.select.every=500``: the backup where the
policy is greedy, the policy chosen by held-out episodes, docs/model.md §7g) and
``DIR/sel48k_<instance>_s<seed>`` (that with ``train.episodes=48000 train.select.every=1000
train.select.episodes=2000``). ``--dqn`` takes several dirs.

Run from the repository root: ``python docs/results_rocksample/rocksample_study.py``; writes
``docs/results_rocksample/rocksample.json`` (``--out``) and prints the rows.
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
from dbelief.rl.evaluate import evaluate
from dbelief.rl.rollout import RandomPolicy
from dbelief.runtime.paths import CONF_DIR

INSTANCES = ("7_8", "11_11", "15_15")
SEEDS = (0, 1, 2)
#: Discounted returns as published (Silver and Veness, "Monte-Carlo planning in large POMDPs",
#: NeurIPS 2010, Table 1; SARSOP offline, the online planners 1 s a step).
PUBLISHED = {
    "7_8": {"SARSOP": (21.39, 0.01), "HSVI-BFS": (21.46, 0.22), "AEMS2": (21.37, 0.22),
            "POMCP": (20.71, 0.21), "rollout": (9.46, None)},
    "11_11": {"SARSOP": (21.56, 0.11), "POMCP": (20.01, 0.23), "rollout": (8.70, None)},
    "15_15": {"POMCP": (15.32, 0.28), "rollout": (7.56, None)},
}


def cfg_for(instance: str, *overrides: str):
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        return compose("config", overrides=["env=rocksample", f"env.instance={instance}", "method=normal",
                                            *overrides])


def mean_sem(values):
    m = statistics.fmean(values)
    return m, (statistics.stdev(values) / len(values) ** 0.5 if len(values) > 1 else 0.0)


def random_policy(instance: str) -> dict:
    runs = []
    for s in SEEDS:
        env = make_env(cfg_for(instance), 1000, seed=1_000_003 + s)
        runs.append(evaluate(env, RandomPolicy(env.action_spec.space.n, torch.Generator().manual_seed(s)), 1000))
    return summary(runs)


def summary(runs: list[dict]) -> dict:
    d, sd = mean_sem([r["mean_discounted_return"] for r in runs])
    u, su = mean_sem([r["mean_return"] for r in runs])
    return {"discounted": d, "discounted_sem": sd, "undiscounted": u, "undiscounted_sem": su,
            "per_seed": [r["mean_discounted_return"] for r in runs],
            "mean_length": statistics.fmean(r["mean_length"] for r in runs)}


def qmdp(instance: str, out: Path, seeds=SEEDS, tie_break: str = "random") -> dict:
    """QMDP's runs ``out/qmdp_<instance>_s<seed>`` (``tie_break="information"``:
    ``out/qmdp_info_<instance>_s<seed>``, with ``learner.tie_break=information``), made where
    they are missing."""
    runs, wall = [], []
    for s in seeds:
        d = out / (f"qmdp_{instance}_s{s}" if tie_break == "random" else f"qmdp_info_{instance}_s{s}")
        if not (d / "eval.json").is_file():
            t0 = time.perf_counter()
            subprocess.run([sys.executable, "-m", "dbelief.train", "env=rocksample", f"env.instance={instance}",
                            "learner=qmdp", "method=normal", "filter=factored", f"seed={s}", f"output_dir={d}",
                            f"learner.tie_break={tie_break}", "train.progress=false"],
                           check=True, stdout=subprocess.DEVNULL)
            wall.append(time.perf_counter() - t0)
        runs.append(json.loads((d / "eval.json").read_text()))
    return {**summary(runs), "wall_s": wall}


def throughput(instance: str, B: int = 4096) -> float:
    env = make_env(cfg_for(instance), B, seed=0)
    policy = RandomPolicy(env.action_spec.space.n, torch.Generator().manual_seed(0))
    td = env.reset()

    def run(steps):
        nonlocal td
        for _ in range(steps):
            td = env.step_and_maybe_reset(policy(td))[1]

    run(5)
    times = []
    for _ in range(5):
        t0 = time.perf_counter()
        run(20)
        times.append(time.perf_counter() - t0)
    return 20 * B / statistics.median(times)


def load_peers(folder: Path = Path(__file__).with_name("peer")) -> dict:
    """pomdp_py's records (docs/results_rocksample/peer/pomdp_py_<instance>.json), by instance."""
    return {p.stem.removeprefix("pomdp_py_"): json.loads(p.read_text())
            for p in sorted(folder.glob("pomdp_py_*.json"))}


def peer_rules_table(peers: dict) -> str:
    """How pomdp_py's RockSample differs from docs/model.md §9 and what was done about it, from
    its RS(7,8) record (the same list for every instance)."""
    rows = next(iter(peers.values()))["rule_differences"]
    cell = lambda t: str(t).replace("|", "/").replace("\n", " ")  # noqa: E731
    lines = ["| rule | pomdp_py | here |", "|---|---|---|"]
    lines += [f"| {cell(r['rule'])} | {cell(r['pomdp_py'])} | {cell(r['handling'])} |" for r in rows]
    return "\n".join(lines)


#: The DQN columns: (record key, run-dir prefix, the record file read in each run dir).
DQN_COLUMNS = (("dqn", "dqn", "eval.json"), ("dqn_slb_eval", "dqn", "selfloop.json"),
               ("dqn_select", "sel", "eval.json"), ("dqn_select48k", "sel48k", "eval.json"),
               ("dqn_slb", "slb", "eval.json"), ("dqn_log", "dqn_log", "eval.json"),
               ("dqn_info", "dqn_info", "eval.json"))


def dqn_runs(roots, instance: str, prefix: str = "dqn", record: str = "eval.json") -> dict | None:
    """The summary of the DQN runs ``<root>/<prefix>_<instance>_s<seed>/<record>`` over the
    dirs ``roots``: ``dqn`` (the margin over QMDP's tied best actions), ``dqn_log`` (that, and
    the log input), ``dqn_info`` (the demonstrator that breaks its ties by information),
    ``slb`` (the self-loop backup) or ``sel`` (the backup where greedy, and the policy chosen by
    held-out episodes, ``train.select``); ``record`` ``selfloop.json``: the re-evaluation with
    the backup."""
    paths = sorted(p for root in roots or () for p in Path(root).glob(f"{prefix}_{instance}_s*/{record}"))
    runs = [json.loads(p.read_text()) for p in paths]
    return summary(runs) if runs else None


def _pm(row: dict | None, key: str = "discounted") -> str:
    if not row or key not in row:
        return "—"
    n = len(row.get("per_seed", []))
    if n == 1:  # no spread over seeds to give
        return f"{row[key]:.2f} (1 seed)"
    return f"{row[key]:.2f} ± {row[key + '_sem']:.2f} ({n} seeds)"


def _published(row: dict, name: str) -> str:
    v = row["published"].get(name)
    if v is None:
        return "—"
    return f"{v[0]:.2f}" + ("" if v[1] is None else f" ± {v[1]:.2f}")


def table(record: dict, peers: dict | None = None) -> str:
    """The table of docs/results_rocksample.md from this script's record and pomdp_py's runs
    (``peers``: instance -> its record, docs/results_rocksample/peer/)."""
    lines = ["| instance | random | QMDP | QMDP, ties by information | DQN on the belief | "
             "DQN, self-loop backup at evaluation | DQN, backup at evaluation, chosen by held-out episodes | "
             "the same, 48,000 training episodes | "
             "DQN, self-loop backup | "
             "DQN, log input | DQN, demonstrator ties by information | SARSOP | POMCP (published) | "
             "POMCP, pomdp_py here | dbelief env-steps/s at B = 4,096 |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for inst, row in record["rows"].items():
        peer = (peers or {}).get(inst)
        peer_cell = "—"
        if peer:
            se = peer["se_discounted_return"]
            peer_cell = (f"{peer['mean_discounted_return']:.2f}" + ("" if se != se else f" ± {se:.2f}")
                         + f" ({peer['episodes']} episode{'s' if peer['episodes'] != 1 else ''}, "
                         f"{peer['mean_seconds_per_decision']:.1f} s a step)")
        rate = row.get("env_steps_per_s_B4096")
        lines.append(f"| RS({inst.replace('_', ', ')}) | {_pm(row['random'])} | {_pm(row.get('qmdp'))} | "
                     f"{_pm(row.get('qmdp_info'))} | {_pm(row.get('dqn'))} | {_pm(row.get('dqn_slb_eval'))} | "
                     f"{_pm(row.get('dqn_select'))} | {_pm(row.get('dqn_select48k'))} | "
                     f"{_pm(row.get('dqn_slb'))} | {_pm(row.get('dqn_log'))} | "
                     f"{_pm(row.get('dqn_info'))} | {_published(row, 'SARSOP')} | {_published(row, 'POMCP')} | "
                     f"{peer_cell} | {'—' if rate is None else f'{rate:,.0f}'} |")
    return "\n".join(lines)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", type=Path, default=Path(__file__).with_name("rocksample.json"))
    p.add_argument("--runs", type=Path, default=Path("outputs/rocksample"), help="where the QMDP runs go")
    p.add_argument("--dqn", type=Path, nargs="*", default=[],
                   help="dirs of dqn_<instance>_s<seed>, dqn_log_..., dqn_info_..., slb_... and sel_... runs (their eval.json)")
    p.add_argument("--instances", nargs="*", default=list(INSTANCES))
    p.add_argument("--seeds", nargs="*", type=int, default=list(SEEDS),
                   help="QMDP's evaluation seeds (RS(15,15)'s planner takes 15-20 min to build a seed here)")
    p.add_argument("--parts", nargs="*", default=["random", "qmdp", "qmdp_info", "throughput"],
                   help="which columns to (re)measure (random, qmdp, qmdp_info, throughput); the others are kept from --out")
    args = p.parse_args()
    torch.set_num_threads(1)
    old = json.loads(args.out.read_text()) if args.out.is_file() else {}
    rows = old.get("rows", {})
    for inst in args.instances:
        row = rows.get(inst, {})
        row["published"] = {k: list(v) for k, v in PUBLISHED[inst].items()}
        if "random" in args.parts:
            row["random"] = random_policy(inst)
        if "throughput" in args.parts:
            row["env_steps_per_s_B4096"] = throughput(inst)
        for part, tie_break in (("qmdp", "random"), ("qmdp_info", "information")):
            if part in args.parts:
                try:
                    row[part] = qmdp(inst, args.runs, args.seeds, tie_break)
                except subprocess.CalledProcessError as e:
                    row[part] = {"error": f"exit {e.returncode}"}
        for part, prefix, record in DQN_COLUMNS:
            runs = dqn_runs(args.dqn, inst, prefix, record)
            if runs is not None:
                row[part] = runs
        rows[inst] = row
        print(inst, json.dumps(row), flush=True)
        args.out.write_text(json.dumps({"machine": "2-core CPU, torch 2.13.0+cpu, one thread",
                                        "rows": rows}, indent=1) + "\n")
    print(table({"rows": rows}, load_peers()))


if __name__ == "__main__":
    main()

"""The scale study of docs/results_scale.md: the fetch task on generated maps (docs/model.md
§1b) of N = 13, 25, 49, 97 with R = 2, 4, 8, 16 rooms.

For each (N, R), map_seed 0:

- belief quality: ``python -m dbelief.belief_eval env=generated ... belief_eval.methods=[normal]``
  (the factored, projected and exact filters on the same held-out streams; NLL per step);
- QMDP on the projected and the exact filter, evaluation seeds 0, 1, 2 (1,000 greedy episodes
  each from the hall, ``python -m dbelief.train learner=qmdp method=normal``);
- the cost of an env step with each filter at ``B`` envs, one thread (random policy, median of
  interleaved repeats as ``python -m dbelief.bench`` times them).

Run from the repository root: ``python docs/results_scale/scale_study.py [--out DIR]``; it
writes ``scale.json`` under ``--out`` (default ``outputs/scale``) and prints the table
(``--costs-only --B 256``: the step costs at 256 envs alone, ``us_per_env_step_B256.json``). DQN on
the projected belief at N = 25 is a separate sweep (docs/results_scale.md gives the command).
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time
from pathlib import Path

LAYOUTS = [(13, 2), (25, 4), (49, 8), (97, 16)]
SEEDS = [0, 1, 2]


def run(cmd: list[str]) -> None:
    subprocess.run([sys.executable, "-m", *cmd], check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def env_args(size: int, rooms: int) -> list[str]:
    return ["env=generated", f"env.size={size}", f"env.rooms={rooms}", "env.map_seed=0"]


def belief_quality(size, rooms, out: Path) -> dict:
    d = out / f"belief_eval_{size}_{rooms}"
    if not (d / "belief_eval.json").is_file():
        run(["dbelief.belief_eval", *env_args(size, rooms), "belief_eval.methods=[normal]",
             "belief_eval.observation_fit=false", f"hydra.run.dir={d}"])
    data = json.loads((d / "belief_eval.json").read_text())
    return {f: data[f"{f}/normal"]["nll"] for f in ("factored", "projected", "exact")}


def qmdp(size, rooms, out: Path) -> dict:
    res = {}
    for f in ("projected", "exact"):
        runs = []
        for s in SEEDS:
            d = out / f"qmdp_{size}_{rooms}_{f}_s{s}"
            if not (d / "eval.json").is_file():
                run(["dbelief.train", *env_args(size, rooms), "learner=qmdp", "method=normal",
                     f"filter={f}", f"seed={s}", f"output_dir={d}"])
            runs.append(json.loads((d / "eval.json").read_text()))
        ret = [r["mean_return"] for r in runs]
        res[f] = {"success": statistics.mean(r["success_rate"] for r in runs),
                  "return": statistics.mean(ret),
                  "return_sem": statistics.stdev(ret) / len(ret) ** 0.5, "per_seed": ret}
    return res


def step_cost(size, rooms, B: int) -> dict:
    """µs per env step (per env) of each filter at ``B`` envs, timed in interleaved repeats."""
    import torch
    from hydra import compose, initialize_config_dir
    from omegaconf import OmegaConf

    from dbelief.cli.bench import timed_alternating
    from dbelief.rl.builders import make_env
    from dbelief.rl.rollout import RandomPolicy, Rollout
    from dbelief.runtime.paths import CONF_DIR

    torch.set_num_threads(1)
    steps = {}
    with initialize_config_dir(str(CONF_DIR), version_base=None):
        for f in ("factored", "projected", "exact"):
            cfg = compose("config", overrides=[*env_args(size, rooms), f"filter={f}", "method=normal"])
            env = make_env(cfg, B, seed=0)
            steps[f] = Rollout(env, RandomPolicy(4, torch.Generator().manual_seed(0))).step
    bench = OmegaConf.create({"bench": {"warmup": 3, "min_time_s": 0.3, "repeats": 5}})
    rates = timed_alternating(steps, bench)
    return {f: 1e6 / (rate * B) for f, rate in rates.items()}


def dqn(size, rooms, out: Path) -> dict | None:
    """DQN on the projected belief, from the sweep docs/results_scale.md gives, where it ran."""
    runs = [json.loads(f.read_text()) for f in sorted((out / f"dqn_{size}_{rooms}").glob("*/eval.json"))]
    if not runs:
        return None
    ret = [r["mean_return"] for r in runs]
    return {"seeds": len(runs), "success": statistics.mean(r["success_rate"] for r in runs),
            "return": statistics.mean(ret), "return_sem": statistics.stdev(ret) / len(ret) ** 0.5}


def cost_exponent(results: dict, filter: str) -> float:
    """The least-squares slope of log(µs per env step) against log(free cells)."""
    import math

    pts = [(math.log(r["free_cells"]), math.log(r["us_per_env_step"][filter])) for r in results.values()]
    mx, my = statistics.mean(x for x, _ in pts), statistics.mean(y for _, y in pts)
    return sum((x - mx) * (y - my) for x, y in pts) / sum((x - mx) ** 2 for x, _ in pts)


def table(results: dict) -> str:
    """The table of docs/results_scale.md, from ``scale.json``."""
    lines = ["| N, R | free cells | NLL factored / projected / exact | QMDP success, return (projected / exact) "
             "| DQN on projected: success, return | µs per env-step at B = 4,096: factored / projected / exact |",
             "|---|---|---|---|---|---|"]
    for key, r in results.items():
        size, rooms = key.split("_")
        q = r["qmdp"]
        qm = " / ".join(f"{100 * q[f]['success']:.1f} %, {q[f]['return']:.2f} ± {q[f]['return_sem']:.2f}"
                        for f in ("projected", "exact"))
        d = r.get("dqn")
        dq = f"{100 * d['success']:.1f} %, {d['return']:.2f} ± {d['return_sem']:.2f} ({d['seeds']} seeds)" if d else "not run"
        us = " / ".join(f"{r['us_per_env_step'][f]:.2f}" for f in ("factored", "projected", "exact"))
        nll = " / ".join(f"{r['nll'][f]:.4f}" for f in ("factored", "projected", "exact"))
        lines.append(f"| {size}, {rooms} | {r['free_cells']:,} | {nll} | {qm} | {dq} | {us} |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="outputs/scale")
    ap.add_argument("--B", type=int, default=4096)
    ap.add_argument("--costs-only", action="store_true",
                    help="time the env step of each filter at --B envs only (us_per_env_step_B<B>.json)")
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.costs_only:
        costs = {f"{n}_{r}": step_cost(n, r, args.B) for n, r in LAYOUTS}
        (out / f"us_per_env_step_B{args.B}.json").write_text(json.dumps(costs, indent=1))
        print(json.dumps(costs, indent=1))
        return
    path = out / "scale.json"
    results = json.loads(path.read_text()) if path.is_file() else {}
    from dbelief.domains.fetch import FetchMap, generate_map

    for size, rooms in LAYOUTS:
        key = f"{size}_{rooms}"
        row = results.get(key, {})
        t = time.perf_counter()
        row["free_cells"] = FetchMap(**generate_map(size, rooms, 0)).n_free
        if "nll" not in row:
            row["nll"] = belief_quality(size, rooms, out)
        if "qmdp" not in row:
            row["qmdp"] = qmdp(size, rooms, out)
        if "us_per_env_step" not in row:
            row["us_per_env_step"] = step_cost(size, rooms, args.B)
        row["B"] = args.B
        row["dqn"] = dqn(size, rooms, out)
        results[key] = row
        path.write_text(json.dumps(results, indent=1))
        print(f"N={size} R={rooms}: {row['free_cells']} free cells, {time.perf_counter() - t:.0f} s", flush=True)
    print(table(results))
    for f in ("factored", "projected", "exact"):
        print(f"cost exponent of {f} (µs per env step ~ free cells^k): k = {cost_exponent(results, f):.2f}")


if __name__ == "__main__":
    main()

"""How a trained run's greedy policy spends its steps on RockSample (docs/results_rocksample.md).

Rolls the policy saved in each run dir out from the start, greedily, on 100 envs of the run's
own evaluation seed (``seed + eval.seed_offset``, as ``eval.json``'s episodes), until every
episode has ended (the exit, or the env's step limit), and prints the steps an episode and the
share of the steps each action took.

Run from the repository root: ``python docs/results_rocksample/greedy_actions.py RUN [RUN ...]``.
"""

from __future__ import annotations

import argparse
import collections

import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type, step_mdp

from dbelief.cli.evaluate import SavedRun
from dbelief.rl.builders import make_env


def action_shares(run_dir: str, envs: int = 100) -> tuple[float, dict]:
    """Steps an episode, and each action's share of the steps, of ``run_dir``'s greedy policy."""
    run = SavedRun(run_dir, ())
    cfg = run.cfg
    env = make_env(cfg, envs, seed=int(cfg.seed) + int(cfg.eval.seed_offset), start="hall")
    learner = run.learner(env)
    names = env.base_env.base_env.rules.action_names
    td = env.reset()
    running = torch.ones(envs, dtype=torch.bool)
    counts = collections.Counter()
    # Exploration off, as in the evaluation: without it ε-greedy would still act at its final ε.
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        while running.any():
            td = learner.policy(td)
            counts.update(td["action"].reshape(-1)[running].tolist())
            td = env.step(td)
            running &= ~td["next", "done"].reshape(-1)
            td = step_mdp(td)
    steps = sum(counts.values())
    return steps / envs, {names[a]: n / steps for a, n in sorted(counts.items())}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("runs", nargs="+", help="run dirs of RockSample runs (python -m dbelief.train env=rocksample ...)")
    args = p.parse_args()
    torch.set_num_threads(1)
    for run_dir in args.runs:
        length, shares = action_shares(run_dir)
        top = ", ".join(f"{a} {100 * s:.0f} %" for a, s in sorted(shares.items(), key=lambda x: -x[1])[:4])
        print(f"{run_dir}: {length:.1f} steps an episode; {top}")


if __name__ == "__main__":
    main()

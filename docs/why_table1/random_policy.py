"""How often a uniformly random policy fetches the object (docs/why_table1/report.md, "the
exploration problem"): ``python docs/why_table1/random_policy.py [--episodes N] [--start hall|any]``.

Runs ``N`` episodes of uniformly random actions on the default map and rules (model §1) and
prints the success, crash and time-out rates and the mean episode length, as the greedy
evaluation counts them. Tabular Q-learning's ε-greedy exploration starts as this policy.
"""

import argparse
import json

import torch
from omegaconf import OmegaConf

from dbelief.domains.fetch.env import FetchEnv
from dbelief.rl.evaluate import evaluate
from dbelief.rl.rollout import RandomPolicy
from dbelief.runtime.paths import CONF_DIR


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=1_000_000)
    parser.add_argument("--start", default="hall", choices=["hall", "any"])
    parser.add_argument("--envs", type=int, default=4096)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    env_cfg = OmegaConf.load(CONF_DIR / "env" / "fetch.yaml")   # the default map and rules
    env = FetchEnv(**{**env_cfg, "start": args.start}, batch_size=[args.envs], seed=args.seed)
    ends = evaluate(env, RandomPolicy(4, torch.Generator().manual_seed(args.seed)), episodes=args.episodes)
    ends["start"] = args.start
    print(json.dumps(ends))
    return ends


if __name__ == "__main__":
    main()

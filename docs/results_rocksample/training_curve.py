"""How a DQN run's greedy policy changes along its training (docs/results_rocksample.md).

Trains one run in sessions of ``--every`` episodes (``train.episodes_per_session``: each session
resumes the last exactly, so the run is the uninterrupted one), keeps a copy of the run dir's
checkpoint after each session, and re-evaluates every copy greedily (``python -m
dbelief.evaluate``'s code, with ``--evaluate`` overrides such as
``learner.self_loop_backup=true``) on two disjoint sets of episodes: ``--val-episodes`` of a
validation seed (``eval.seed_offset=2000003``: neither a training nor an evaluation seed) and
the run's own evaluation episodes (those of its ``eval.json``). Prints one row per copy and
writes them to ``OUT/curve.json``.

It measures whether choosing the policy by held-out episodes would beat the last one, and by
how much on the evaluation episodes.

Run from the repository root:
``python docs/results_rocksample/training_curve.py OUT --every 1000 --evaluate
learner.self_loop_backup=true -- env=rocksample env.instance=7_8 learner=dqn ...`` (the
overrides of ``python -m dbelief.train`` after ``--``).
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

from hydra import compose, initialize_config_dir

from dbelief.cli.evaluate import reevaluate
from dbelief.cli.train import train
from dbelief.runtime.checkpoint import load_checkpoint
from dbelief.runtime.paths import CONF_DIR

#: The validation episodes' seed offset: disjoint from training (``seed``) and evaluation
#: (``seed + eval.seed_offset``, 1000003 by default) seeds.
VAL_OFFSET = 2000003


def command(*overrides: str):
    """What ``python -m dbelief.train OVERRIDES`` runs."""
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        cfg = compose("config", overrides=list(overrides))
    return train(cfg, overrides=list(overrides))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("out", type=Path, help="the run dir (made) and the copies beside it")
    p.add_argument("--every", type=int, default=1000, help="episodes between copies")
    p.add_argument("--val-episodes", type=int, default=500)
    p.add_argument("--evaluate", nargs="*", default=[], help="overrides of each re-evaluation")
    argv = sys.argv[1:]
    cut = argv.index("--") if "--" in argv else len(argv)
    args = p.parse_args(argv[:cut])
    args.overrides = argv[cut + 1:]
    run = args.out / "run"
    base = [*args.overrides, f"train.episodes_per_session={args.every}", "train.progress=false",
            f"output_dir={run}"]
    copies = []
    while True:
        done = command(*base) is not None
        episodes = int(load_checkpoint(run / "checkpoint.pt")["episodes"])
        copy = args.out / f"at_{episodes}"
        shutil.rmtree(copy, ignore_errors=True)
        copy.mkdir(parents=True)
        for name in ("config.yaml", "checkpoint.pt"):
            shutil.copy2(run / name, copy / name)
        copies.append((episodes, copy))
        if done:
            break
    rows = []
    for episodes, copy in copies:
        val = reevaluate(copy, [*args.evaluate, f"eval.seed_offset={VAL_OFFSET}",
                                f"eval.episodes={args.val_episodes}", f"eval.num_envs={args.val_episodes}"],
                         out="val.json")
        test = reevaluate(copy, list(args.evaluate), out="test.json")
        row = {"episodes": episodes, "val": val["mean_discounted_return"],
               "test": test["mean_discounted_return"], "test_sem": test["discounted_return_sem"],
               "test_timeout_rate": test["timeout_rate"]}
        rows.append(row)
        print(json.dumps(row), flush=True)
    best = max(rows, key=lambda r: r["val"])
    summary = {"rows": rows, "best_by_val": best, "last": rows[-1],
               "overrides": list(args.overrides), "evaluate": list(args.evaluate)}
    (args.out / "curve.json").write_text(json.dumps(summary, indent=2) + "\n")
    print(f"last: test {rows[-1]['test']:.2f}; chosen by validation (episode {best['episodes']}): "
          f"test {best['test']:.2f}")


if __name__ == "__main__":
    main()

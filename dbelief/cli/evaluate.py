"""Re-evaluate a saved run: ``python -m dbelief.evaluate RUN_DIR [eval.episodes=N ...]``.

Rebuilds the run's evaluation env and learner from its ``config.yaml`` and ``checkpoint.pt``
(:class:`~dbelief.runtime.saved_run.SavedRun`), restores the global generators as they were when the
checkpoint was written, and runs the greedy evaluation of ``dbelief.train`` (model §7). With no
overrides, the record equals the run's own ``eval.json``; with overrides (``eval.episodes``,
``eval.num_envs``, ``eval.seed_offset``, ``device``, ...) it is a new evaluation of the same
policy. Writes ``reeval.json`` (or ``--out NAME``) into the run dir, never ``eval.json``, and
prints it.
"""

from __future__ import annotations

import json
import sys

import torch

from dbelief.rl.builders import filter_name, make_env, reads_true_state
from dbelief.rl.evaluate import evaluate
from dbelief.runtime.saved_run import SavedRun
from dbelief.runtime.budget import Budget, positive_int
from dbelief.runtime.checkpoint import set_rng_state
from dbelief._files import write_json
from dbelief.runtime.errors import ArgumentParser, run_command

__all__ = ["reevaluate", "main"]


def reevaluate(run_dir, overrides=(), out: str | None = "reeval.json") -> dict:
    """Evaluate the policy saved in ``run_dir``; returns the record (the keys of
    ``eval.json``, and ``overrides``) and writes it to ``run_dir / out`` unless ``out`` is None.

    Raises:
        ValueError: ``out`` is ``eval.json`` (the run's own result stays as it is), or a bad
            override.
        CheckpointError: no usable run in ``run_dir``.
    """
    if out is not None and (out == "eval.json" or "/" in out or not out.endswith(".json")):
        raise ValueError(f"--out must be a file name ending in .json other than eval.json, got {out!r}")
    run = SavedRun(run_dir, overrides)
    cfg, ckpt = run.cfg, run.checkpoint
    budget = Budget.from_cfg(cfg)
    if cfg.get("num_threads"):
        torch.set_num_threads(positive_int("num_threads", cfg.num_threads))
    env = make_env(cfg, budget.eval_envs, seed=int(cfg.seed) + int(cfg.eval.seed_offset), start="hall",
                   return_state=reads_true_state(cfg))
    learner = run.learner(env)
    # The training command evaluates right after its last checkpoint, so the global generators
    # (read by library parts such as a network's dropout or TorchRL's modules) start there.
    set_rng_state(ckpt["rng"])
    result = evaluate(env, learner.policy, budget.eval_episodes)
    record = {
        "filter": filter_name(cfg), "method": cfg.method.name, "learner": cfg.learner.name,
        "seed": int(cfg.seed), **result,
        "train_episodes": int(ckpt["episodes"]), "train_env_steps": int(ckpt["env_steps"]),
        "train_updates": learner.updates,
        **{f"final_{k}": v for k, v in learner.metrics().items()},
        "overrides": list(run.overrides),
    }
    if out is not None:
        write_json(run.path / out, record)
    return record


def main(argv=None) -> int:
    """``python -m dbelief.evaluate RUN_DIR [key=value | +key=value ...]``: prints the record and returns 0; a
    user's mistake is one line on stderr and exit status 1."""
    return run_command(_main, "dbelief.evaluate", list(sys.argv[1:] if argv is None else argv))


def _main(argv) -> int:
    parser = ArgumentParser(
        prog="python -m dbelief.evaluate",
        description="Re-evaluate a run of `python -m dbelief.train` from its checkpoint "
                    "(writes RUN_DIR/reeval.json, prints it). The run's config is built only "
                    "from dbelief's own parts; trust=[mypkg] (anywhere among the arguments) "
                    "also allows the callables of mypkg that it names.")
    parser.add_argument("run_dir", help="a run dir written by python -m dbelief.train")
    parser.add_argument("overrides", nargs="*", metavar="key=value",
                        help="changes to the run's config, e.g. eval.episodes=5000; +key=value adds "
                             "an option the run predates, e.g. +learner.self_loop_backup=true")
    parser.add_argument("--out", default="reeval.json", help="file name in the run dir (default reeval.json)")
    args = parser.parse_args(argv)
    record = reevaluate(args.run_dir, args.overrides, out=args.out)
    print(json.dumps(record, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""The training command: ``python -m dbelief.train method=proposed learner=tabular``.

:func:`train` runs one training from a composed config; :func:`main` is its ``@hydra.main``,
returning the evaluation success rate so that Hydra sweepers can optimize it.

Builds the transformed env, the learner and the evaluation env, trains for ``train.episodes``
completed episodes over ``train.num_envs`` batched envs (:class:`~dbelief.runtime.loop.TrainingLoop`),
then evaluates greedily on seeds disjoint from training. Writes into the run dir:
``config.yaml`` (resolved), ``metrics.csv``, ``checkpoint.pt``, ``eval.json`` (results only, so
that the same config and seed give the same file) and ``timing.json`` (wall times).

Reliability: a checkpoint is written at the start, every
``train.checkpoint_interval`` episodes and at the end, so ``train.resume=RUN_DIR`` -- or
rerunning into a run dir that holds a checkpoint -- continues as if the run had never stopped.
SIGINT or SIGTERM finish the current step, write a checkpoint, log the command that resumes,
and raise :class:`~dbelief.runtime.signals.Interrupted`; during the final evaluation they act as
usual (the last checkpoint is on disk, and rerunning the command evaluates again). The command
(:func:`main`) then exits with ``128 + signal``. A run that writes elsewhere than Hydra's run
dir (``train.resume``, ``output_dir``), or one refused before it wrote anything (a bad config
value), leaves no Hydra run dir behind.
"""

from __future__ import annotations

import json
import logging
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import hydra
import torch
from omegaconf import DictConfig, OmegaConf

from dbelief._files import atomic_write, remove_temporaries, write_json
from dbelief.rl.builders import (
    add_env_transforms, belief_transform, filter_name, make_env, make_learner, reads_true_state,
)
from dbelief.rl.evaluate import evaluate
from dbelief.rl.learners.qmdp import QMDPPlanner
from dbelief.runtime.budget import Budget, boolean, integer, positive_int
from dbelief.runtime.errors import job, run_command
from dbelief.runtime.loggers import logger_backend, make_logger
from dbelief.runtime.loop import TrainingLoop, metric_fields
from dbelief.runtime.metrics import MetricsCSV, MetricsSink
from dbelief.runtime.paths import CONF_DIR
from dbelief.runtime.rundir import (
    CHECKPOINT, hydra_dir, log_into, remove_if_stray, resume_command, resumes, run_dir,
)
from dbelief.runtime.saved_run import RESUMABLE_KEYS, resumed_config
from dbelief.runtime.selection import VALIDATION_CSV, selector_from_cfg
from dbelief.runtime.signals import Interrupted, StopOnSignal

__all__ = ["main", "train", "RESUMABLE_KEYS", "OUTPUTS"]

log = logging.getLogger("dbelief.train")

OUTPUTS = ("config.yaml", "metrics.csv", "eval.json", "timing.json", VALIDATION_CSV)


def train(cfg: DictConfig, on_log: Callable[[dict, object], None] | None = None,
          overrides: Sequence[str] | None = None) -> dict | None:
    """Train, evaluate and write the run's outputs.

    Args:
        cfg: a config composed from ``conf/config.yaml``.
        on_log: called as ``on_log(row, learner)`` after each metrics row is written (e.g. by
            ``dbelief.soak``, to measure memory).
        overrides: the command line's Hydra overrides that composed ``cfg`` (the command
            passes them). Where they are given and the run resumes (``train.resume``, or a run
            dir that holds a checkpoint), the run's own saved config is used, with these on top
            where they may change (:func:`~dbelief.runtime.saved_run.resumed_config`); where
            they are not, ``cfg`` must equal the saved config outside
            :data:`RESUMABLE_KEYS`.

    Returns:
        The evaluation record (what ``eval.json`` holds: ``success_rate``, ``mean_return``,
        ...), or ``None`` where ``train.episodes_per_session`` stopped the run before the end
        (rerunning into the same run dir continues it).

    Raises:
        Interrupted: on SIGINT/SIGTERM, after the checkpoint is written.
        CheckpointError: where the run dir's checkpoint is damaged, foreign or incompatible.
    """
    if overrides is not None:
        source = resumes(cfg)
        if source is not None:
            cfg = resumed_config(cfg, source, overrides, CONF_DIR)
    budget = Budget.from_cfg(cfg)
    seed = integer("seed", cfg.seed)
    logger_backend(cfg)
    if cfg.get("num_threads"):
        torch.set_num_threads(positive_int("num_threads", cfg.num_threads))
    # Seeded once here for library parts that draw from the global generator (TorchRL's
    # EGreedyModule, a network's initial weights); a resume restores its state from the
    # checkpoint. dbelief's own draws use their own generators.
    torch.manual_seed(seed)
    # Everything is built (and validated) before the first step.
    # Only a learner that reads the true state gets it in the tensordict.
    state = reads_true_state(cfg)
    env = make_env(cfg, budget.num_envs, return_state=state)
    eval_seed = seed + integer("eval.seed_offset", cfg.eval.seed_offset)
    eval_env = make_env(cfg, budget.eval_envs, seed=eval_seed, start="hall", return_state=state)
    learner = make_learner(cfg, env, budget.episodes)
    # Value iteration (the QMDP planner's, or a DQN or DRQN demonstrator's) runs here, before the
    # run dir is made and outside the timed training and evaluation, as it did when the planner
    # built it on construction; it is lazy so that re-evaluating a DQN run skips it (QMDPPlanner.q).
    for planner in (learner, getattr(learner, "planner", None)):
        if isinstance(planner, QMDPPlanner):
            _ = planner.q
    add_env_transforms(eval_env, learner)  # e.g. a recurrent learner's InitTracker and primer
    selector = selector_from_cfg(cfg, learner, return_state=state)  # train.select; None by default
    if hasattr(learner, "keep_replay"):  # a replay learner: what its checkpoints hold
        learner.keep_replay = boolean("checkpoint.replay", (cfg.get("checkpoint") or {}).get("replay", True))
    out = run_dir(cfg)
    log_into(out)
    if selector is not None:
        selector.csv_path = out / VALIDATION_CSV
    sink: MetricsSink | None = None  # metrics.csv (and the logger's mirror), once the run is open

    def on_row(row: dict) -> None:
        sink.write(row)
        if on_log is not None:
            on_log(row, learner)

    loop = TrainingLoop(env, learner, budget, out / CHECKPOINT,
                        OmegaConf.to_container(cfg, resolve=True), on_row=on_row,
                        progress=cfg.train.get("progress", True),
                        desc=f"{filter_name(cfg)}/{cfg.method.name}/{cfg.learner.name}", selector=selector)
    opened = _open_run(cfg, loop, out, budget)
    if isinstance(opened, dict):
        return opened
    st, metrics = opened
    sink = MetricsSink(metrics, make_logger(cfg, out))
    log.info("run dir %s: filter=%s method=%s learner=%s seed=%s, %d episodes on %d envs",
             out, filter_name(cfg), cfg.method.name, cfg.learner.name, cfg.seed, budget.episodes, budget.num_envs)
    with StopOnSignal() as stop:
        finished = loop.run(st, stop)
    # A signal that came after the last step still stops the run (before the evaluation).
    if not finished or stop.signum is not None:
        command = resume_command(out)
        log.warning("stopped at episode %d (%d env steps); checkpoint %s. Resume with: %s",
                    st.episodes, st.steps, out / CHECKPOINT, command)
        if stop.signum is not None:
            raise Interrupted(stop.signum, out, command)
        return None

    t1 = time.perf_counter()
    if selector is not None:  # train.select: evaluate the policy the validations chose
        selector.restore(learner)
    trained = getattr(learner, "belief", None)
    if trained is not None:  # learner.train_belief: evaluate with the belief it trained
        belief_transform(eval_env).update.load_state_dict(trained.update.state_dict())
    result = evaluate(eval_env, learner.policy, budget.eval_episodes)
    eval_time = time.perf_counter() - t1
    record = {
        "filter": filter_name(cfg), "method": cfg.method.name, "learner": cfg.learner.name,
        "seed": seed, **result,
        "train_episodes": st.episodes, "train_env_steps": st.steps,
        "train_updates": learner.updates,
        **{f"final_{k}": v for k, v in learner.metrics().items()},
        **({} if selector is None else selector.record()),
    }
    write_json(out / "eval.json", record)
    sink.evaluation(result, st.episodes)
    train_s = max(st.train_time_s, 1e-9)
    write_json(out / "timing.json", {
        "train_time_s": round(st.train_time_s, 3),
        "train_env_steps_per_s": round(st.steps / train_s, 1),
        "train_updates_per_s": round(learner.updates / train_s, 1),
        "eval_time_s": round(eval_time, 3),
        **({} if selector is None else {"validate_time_s": round(selector.time_s, 3)}),
        "sessions": st.sessions,
    })
    log.info("eval over %d episodes: return %.2f ± %.2f, success %.3f (train %.1fs, %d session%s)",
             result["episodes"], result["mean_return"], result["return_sem"],
             result["success_rate"], st.train_time_s, st.sessions, "" if st.sessions == 1 else "s")
    return record


def _open_run(cfg: DictConfig, loop: TrainingLoop, out: Path, budget: Budget):
    """The loop state and metrics file of a fresh or a resumed run; nothing is written before
    the checkpoint (if any) has been loaded and checked. A finished run (its budget spent and
    its ``eval.json`` written) is left as it is: the record of its ``eval.json`` comes back
    instead, and the log says so.

    A fresh run writes its checkpoint first, then ``config.yaml``: a run killed in between
    (SIGKILL, power loss) resumes from that checkpoint and writes the missing ``config.yaml``
    then, so a run dir is never left holding outputs that it refuses to resume."""
    fields = metric_fields(loop.learner)
    config = OmegaConf.to_yaml(cfg, resolve=True)
    if loop.checkpoint.exists():
        st = loop.resume(ignore=RESUMABLE_KEYS)
        if budget.spent(st.episodes, st.steps) and (out / "eval.json").is_file():
            log.info("%s is a finished run (%d episodes, %d env steps; eval.json written): "
                     "nothing to do, and nothing in it changed. A new evaluation: "
                     "python -m dbelief.evaluate %s", out, st.episodes, st.steps, out)
            return json.loads((out / "eval.json").read_text())
        log.info("resuming %s from episode %d (%d env steps)", out, st.episodes, st.steps)
        remove_temporaries(out)
        if not (out / "config.yaml").exists():
            _write_text(out / "config.yaml", config)
        return st, MetricsCSV(out / "metrics.csv", fields, resumed_at=st.episodes)
    present = [name for name in OUTPUTS if (out / name).exists()]
    if present:
        raise ValueError(
            f"{out} already holds outputs of another run ({', '.join(present)}) but no "
            f"{CHECKPOINT} to resume from; choose another output_dir or remove them"
        )
    remove_temporaries(out)
    st = loop.start_state()
    loop.save(st)
    _write_text(out / "config.yaml", config)
    return st, MetricsCSV(out / "metrics.csv", fields)


def _write_text(path: Path, text: str) -> None:
    atomic_write(path, lambda f: f.write(text.encode()))


def main() -> float | None:
    """``python -m dbelief.train``: a user's mistake is one line on stderr and exit status 1
    (:func:`~dbelief.runtime.errors.run_command`)."""
    return run_command(_main, "dbelief.train")


@hydra.main(version_base="1.3", config_path=str(CONF_DIR), config_name="config")
@job
def _main(cfg: DictConfig) -> float | None:
    from hydra.core.hydra_config import HydraConfig

    try:
        metrics = train(cfg, overrides=list(HydraConfig.get().overrides.task))
    except Interrupted as e:
        sys.exit(128 + e.signum)  # the shell's convention for "ended by this signal"
    finally:
        remove_if_stray(hydra_dir())
    return None if metrics is None else metrics["success_rate"]


if __name__ == "__main__":
    main()

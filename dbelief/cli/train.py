"""The one training loop: ``python -m dbelief.train method=proposed learner=tabular``.

Builds the transformed env, the learner and the evaluation env from the composed config, trains
for ``train.episodes`` completed episodes over ``train.num_envs`` batched envs, then evaluates
greedily on seeds disjoint from training. Writes into the run dir: ``config.yaml`` (resolved),
``metrics.csv``, ``checkpoint.pt``, ``eval.json`` (results only, so that the same config and seed
give the same file) and ``timing.json`` (wall times). Returns the success rate, so Hydra
sweepers can optimize it.

Reliability (issue 7): a checkpoint is written at the start, every
``train.checkpoint_interval`` episodes and at the end; it holds everything the loop carries
(learner, env state and generator, the current tensordict with its beliefs, running returns,
counters, RNG states), so ``train.resume=RUN_DIR`` -- or rerunning into a run dir that holds a
checkpoint -- continues as if the run had never stopped. SIGINT or SIGTERM finish the current
step, write a checkpoint, log the command that resumes, and exit with ``128 + signal``; during
the final evaluation they act as usual (the last checkpoint is on disk, and rerunning the
command evaluates again).
"""

from __future__ import annotations

import csv
import io
import json
import logging
import shlex
import signal
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import hydra
import torch
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDict, TensorDictBase
from tqdm.auto import tqdm

from dbelief.runtime.paths import CONF_DIR
from dbelief.rl.builders import make_env, make_learner
from dbelief.runtime.checkpoint import (
    CheckpointError,
    atomic_write,
    config_differences,
    load_checkpoint,
    save_checkpoint,
)
from dbelief.rl.evaluate import evaluate, summarize

log = logging.getLogger("dbelief.cli.train")

#: The loop's own columns of metrics.csv; each learner's ``metrics()`` keys follow them.
METRIC_FIELDS = [
    "episodes", "env_steps", "mean_return", "success_rate", "updates",
    "env_steps_per_s", "updates_per_s", "wall_time_s",
]
CHECKPOINT = "checkpoint.pt"
OUTPUTS = ("config.yaml", "metrics.csv", "eval.json", "timing.json")
# Config keys that may change when a run is resumed: they steer where output goes, how often it
# is written and how the final evaluation is run, never what the training computes.
RESUMABLE_KEYS = (
    "output_dir", "num_threads", "eval", "train.resume", "train.episodes_per_session",
    "train.progress", "train.log_interval", "train.checkpoint_interval", "logger",
)
RECENT = 500  # episodes behind the progress bar's success rate


class Interrupted(Exception):
    """Training stopped on a signal after writing a checkpoint; ``command`` resumes it."""

    def __init__(self, signum: int, run_dir: Path, command: str):
        super().__init__(f"interrupted by {signal.Signals(signum).name}; resume with: {command}")
        self.signum, self.run_dir, self.command = signum, run_dir, command


# ---------------------------------------------------------------------------- config
def _positive_int(name: str, value, minimum: int = 1) -> int:
    if not (isinstance(value, int) and value >= minimum):
        raise ValueError(f"{name} must be an integer >= {minimum}, got {value!r}")
    return value


def _optional_positive_int(name: str, value) -> int | None:
    return None if value is None else _positive_int(name, value)


@dataclass(frozen=True)
class Budget:
    """The validated sizes of a run (``train.*``, ``eval.*`` in ``conf/config.yaml``)."""

    episodes: int
    num_envs: int
    log_every: int
    ckpt_every: int
    eval_episodes: int
    eval_envs: int
    episodes_per_session: int | None
    max_env_steps: int | None

    @classmethod
    def from_cfg(cls, cfg: DictConfig) -> Budget:
        t, e = cfg.train, cfg.eval
        eval_episodes = _positive_int("eval.episodes", e.episodes)
        return cls(
            # 0: a learner that needs no training (a planner) goes straight to evaluation.
            episodes=_positive_int("train.episodes", t.episodes, minimum=0),
            num_envs=_positive_int("train.num_envs", t.num_envs),
            log_every=_positive_int("train.log_interval", t.log_interval),
            ckpt_every=_positive_int("train.checkpoint_interval", t.checkpoint_interval),
            eval_episodes=eval_episodes,
            eval_envs=min(_positive_int("eval.num_envs", e.num_envs), eval_episodes),
            episodes_per_session=_optional_positive_int(
                "train.episodes_per_session", t.get("episodes_per_session")),
            max_env_steps=_optional_positive_int("train.max_env_steps", t.get("max_env_steps")),
        )


def run_dir(cfg: DictConfig) -> Path:
    """The run's output folder: ``train.resume`` (the run being continued), else
    ``cfg.output_dir``, else Hydra's run dir (never the working directory)."""
    resume = cfg.train.get("resume")
    if resume:
        path = Path(str(resume)).expanduser()
        path = path.parent if path.suffix == ".pt" else path
        if cfg.get("output_dir") and Path(cfg.output_dir).resolve() != path.resolve():
            raise ValueError(
                f"train.resume={resume!r} and output_dir={cfg.output_dir!r} name different run "
                "dirs; a resumed run writes into the dir it resumes"
            )
        if not (path / CHECKPOINT).is_file():
            raise CheckpointError(f"train.resume={resume!r}: no {CHECKPOINT} in {path}")
        return path
    if cfg.get("output_dir"):
        path = Path(cfg.output_dir)
    else:
        from hydra.core.hydra_config import HydraConfig

        if not HydraConfig.initialized():
            raise ValueError("output_dir must be set when train() runs outside @hydra.main")
        path = Path(HydraConfig.get().runtime.output_dir)
    path.mkdir(parents=True, exist_ok=True)
    return path


def resume_command(out: Path) -> str:
    """The command line that continues the run in ``out`` (the same overrides under Hydra)."""
    from hydra.core.hydra_config import HydraConfig

    if not HydraConfig.initialized():
        return f"train(cfg) with this run's config and train.resume={out}"
    overrides = [o for o in HydraConfig.get().overrides.task
                 if not o.lstrip("+~").startswith("train.resume=")]
    return " ".join(["python -m dbelief.train", *map(shlex.quote, overrides),
                     shlex.quote(f"train.resume={out}")])


# ---------------------------------------------------------------------------- outputs
LOGGER_BACKENDS = ("csv", "tensorboard", "wandb")


def _logger_backend(cfg: DictConfig) -> str | None:
    backend = (cfg.get("logger") or {}).get("backend")
    if backend and backend not in LOGGER_BACKENDS:
        raise ValueError(f"logger.backend must be one of {LOGGER_BACKENDS} or null, got {backend!r}")
    return backend or None


def make_logger(cfg: DictConfig, out: Path):
    """TorchRL's logger for ``logger.backend`` (``csv``, ``tensorboard``, ``wandb``, or null for
    none), writing under ``<run dir>/logs``; every metrics row goes to it as ``train/...``
    scalars and the evaluation as ``eval/...``. ``metrics.csv`` stays the run's own record."""
    from torchrl.record.loggers import get_logger

    spec = cfg.get("logger") or {}
    backend = _logger_backend(cfg)
    if backend is None:
        return None
    name = f"{cfg.method.name}_{cfg.learner.name}_seed{cfg.seed}"
    kwargs = {}
    if backend == "wandb":
        kwargs["wandb_kwargs"] = {"project": spec.get("project", "dbelief"), "mode": spec.get("mode", "online")}
    try:
        return get_logger(backend, logger_name=str(out / "logs"), experiment_name=name, **kwargs)
    except ImportError as e:
        raise ValueError(
            f"logger.backend={backend} needs its package ({e}); install it with "
            f"pip install -e '.[{backend}]'"
        ) from None


def log_scalars(logger, prefix: str, row: dict, step: int) -> None:
    if logger is None:
        return
    for k, v in row.items():
        if isinstance(v, (int, float)) and not isinstance(v, bool):
            logger.log_scalar(f"{prefix}/{k}", float(v), step=step)


def write_json(path: Path, data: dict) -> None:
    atomic_write(path, lambda f: f.write((json.dumps(data, indent=2) + "\n").encode()))


class MetricsCSV:
    """One row per logging interval (SPEC: ``train/...`` metrics of the interval's episodes).

    A resumed run passes ``resumed_at``, the episodes of its checkpoint: rows that the stopped
    run logged after that checkpoint are dropped when the first new row is written (the resumed
    run logs them again), so a resume that fails before then leaves the file as it was.
    """

    def __init__(self, path: Path, fields: list[str], resumed_at: int | None = None):
        self.path, self.fields, self.resumed_at = path, fields, resumed_at
        if resumed_at is None:
            with open(path, "w", newline="") as f:
                csv.DictWriter(f, fieldnames=fields).writeheader()

    def write(self, row: dict) -> None:
        if self.resumed_at is not None:
            self._rewrite_after_resume(row)
            return
        with open(self.path, "a", newline="") as f:
            csv.DictWriter(f, fieldnames=self.fields, extrasaction="ignore").writerow(row)

    def _rewrite_after_resume(self, row: dict) -> None:
        kept = []
        if self.path.is_file():
            with open(self.path, newline="") as f:
                kept = [r for r in csv.DictReader(f) if int(r["episodes"]) <= self.resumed_at]
        buf = io.StringIO()
        w = csv.DictWriter(buf, fieldnames=self.fields, extrasaction="ignore")
        w.writeheader()
        w.writerows([*kept, row])
        atomic_write(self.path, lambda f: f.write(buf.getvalue().encode()))
        self.resumed_at = None


# ---------------------------------------------------------------------------- loop state
@dataclass
class LoopState:
    """Everything the loop carries from one step to the next. A checkpoint stores all of it, so
    a resumed run takes exactly the step that the stopped run would have taken next."""

    td: TensorDictBase  # observations and beliefs of the current step (the filter's state)
    ep_return: torch.Tensor  # (B,) return so far of each env's running episode
    episodes: int = 0
    steps: int = 0
    next_log: int = 0
    next_ckpt: int = 0
    log_steps: int = 0  # env steps at the last metrics row
    log_updates: int = 0  # learner updates at the last metrics row
    train_time_s: float = 0.0  # training wall time of the sessions before this one
    sessions: int = 1
    window_returns: torch.Tensor = field(default_factory=lambda: torch.zeros(0))
    window_success: torch.Tensor = field(default_factory=lambda: torch.zeros(0, dtype=torch.bool))
    recent: torch.Tensor = field(default_factory=lambda: torch.zeros(0))

    _TENSORS = ("ep_return", "window_returns", "window_success", "recent")
    _NUMBERS = ("episodes", "steps", "next_log", "next_ckpt", "log_steps", "log_updates",
                "train_time_s", "sessions")

    def to_dict(self) -> dict:
        return {"td": self.td.to_dict(), **{k: getattr(self, k) for k in self._TENSORS + self._NUMBERS}}

    @classmethod
    def from_dict(cls, d: dict, batch_size: int, device) -> LoopState:
        td = TensorDict(d["td"], batch_size=[batch_size], device=device)
        st = cls(td=td, **{k: d[k] for k in cls._NUMBERS if k != "sessions"},
                 **{k: d[k] for k in cls._TENSORS})
        st.ep_return = st.ep_return.to(device)
        st.sessions = int(d["sessions"]) + 1
        return st


def _fresh_state(env, budget: Budget) -> LoopState:
    td = env.reset()
    return LoopState(td=td, ep_return=torch.zeros(budget.num_envs, device=env.device),
                     next_log=budget.log_every, next_ckpt=budget.ckpt_every)


def _rng_state() -> dict:
    cuda = torch.cuda.get_rng_state_all() if torch.cuda.is_initialized() else None
    return {"torch": torch.get_rng_state(), "cuda": cuda}


def _payload(cfg: DictConfig, learner, env, st: LoopState, train_time_s: float = 0.0) -> dict:
    """The checkpoint: ``train_time_s`` is the training wall time of all sessions so far."""
    return {
        "config": OmegaConf.to_container(cfg, resolve=True),
        "learner_class": f"{type(learner).__module__}.{type(learner).__qualname__}",
        "learner": learner.state_dict(),
        "env": env.base_env.state(),
        "loop": {**st.to_dict(), "train_time_s": train_time_s},
        "rng": _rng_state(),
        "episodes": st.episodes,
        "env_steps": st.steps,
    }


def _restore(path: Path, cfg: DictConfig, env, learner, budget: Budget) -> LoopState:
    """Load ``path`` into ``env`` and ``learner``; raise :class:`CheckpointError` (before any
    output is touched) if it is damaged, foreign or from an incompatible config."""
    ckpt = load_checkpoint(path)
    diff = config_differences(ckpt.get("config"), OmegaConf.to_container(cfg, resolve=True),
                              ignore=RESUMABLE_KEYS)
    if diff:
        raise CheckpointError(
            f"{path} comes from a run with a different config, so it cannot be resumed with "
            "this one:\n  " + "\n  ".join(diff)
            + "\nresume with the overrides the run was started with (the 'Resume with:' line it "
            "logged when it stopped), or choose another output_dir"
        )
    try:
        learner.load_state_dict(ckpt["learner"])
        env.base_env.load_state(ckpt["env"])
        st = LoopState.from_dict(ckpt["loop"], budget.num_envs, env.device)
        torch.set_rng_state(ckpt["rng"]["torch"])
        if ckpt["rng"]["cuda"] is not None and torch.cuda.is_available():
            torch.cuda.set_rng_state_all(ckpt["rng"]["cuda"])
    except (KeyError, TypeError, ValueError, RuntimeError, AttributeError) as e:
        raise CheckpointError(f"{path} does not fit this run ({type(e).__name__}: {e})") from None
    return st


# ---------------------------------------------------------------------------- signals
class StopOnSignal:
    """While active, SIGINT and SIGTERM only set :attr:`signum`; the loop reads it after each
    step. The handlers are the previous ones again as soon as one signal arrives, so a second
    Ctrl-C acts at once (the checkpoint on disk is whole, since it is written atomically)."""

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self):
        self.signum: int | None = None
        self._old: dict = {}

    def _handle(self, signum, frame):
        self.signum = signum
        self._restore()

    def _restore(self):
        for s, h in self._old.items():
            signal.signal(s, h)
        self._old = {}

    def __enter__(self) -> StopOnSignal:
        # Python only lets the main thread install handlers; elsewhere signals act as usual.
        if threading.current_thread() is threading.main_thread():
            self._old = {s: signal.signal(s, self._handle) for s in self.SIGNALS}
        return self

    def __exit__(self, *exc):
        self._restore()


# ---------------------------------------------------------------------------- the loop
def _step(env, learner, st: LoopState, budget: Budget) -> int:
    """One batched step and Q-update; return how many episodes it completed (and counted)."""
    B = budget.num_envs
    st.td.set("action", learner.act(st.td, explore=True))
    stepped, st.td = env.step_and_maybe_reset(st.td)
    learner.update(stepped)
    st.steps += B
    nxt = stepped.get("next")
    st.ep_return += nxt.get("reward").reshape(B)
    done = nxt.get("done").reshape(B)
    if not bool(done.any()):
        return 0
    take = min(int(done.sum()), budget.episodes - st.episodes)
    rets = st.ep_return[done][:take].cpu()
    succ = nxt.get("success").reshape(B)[done][:take].cpu()
    st.ep_return = torch.where(done, torch.zeros_like(st.ep_return), st.ep_return)
    st.window_returns = torch.cat([st.window_returns, rets])
    st.window_success = torch.cat([st.window_success, succ])
    st.recent = torch.cat([st.recent, succ.float()])[-RECENT:]
    st.episodes += take
    learner.set_progress(st.episodes)
    return take


def _training_done(st: LoopState, budget: Budget) -> bool:
    return st.episodes >= budget.episodes or (
        budget.max_env_steps is not None and st.steps >= budget.max_env_steps
    )


def _metrics_row(st: LoopState, learner, elapsed: float, interval_s: float) -> dict:
    row = summarize(st.window_returns, st.window_success)
    row.update(learner.metrics())
    dt = max(interval_s, 1e-9)
    row.update(episodes=st.episodes, env_steps=st.steps, wall_time_s=round(elapsed, 3),
               updates=learner.updates,
               env_steps_per_s=round((st.steps - st.log_steps) / dt, 1),
               updates_per_s=round((learner.updates - st.log_updates) / dt, 1))
    return row


def _train_loop(cfg, env, learner, st: LoopState, budget: Budget, out: Path,
                metrics: MetricsCSV, stop: StopOnSignal, on_log) -> bool:
    """Step until the budget is spent (True) or a stop is asked for (False); a stop writes a
    checkpoint first."""
    session_t0 = last_t = time.perf_counter()
    base_time, session_start = st.train_time_s, st.episodes

    def save():
        elapsed = base_time + time.perf_counter() - session_t0
        save_checkpoint(out / CHECKPOINT, _payload(cfg, learner, env, st, train_time_s=elapsed))

    bar = tqdm(total=budget.episodes, initial=st.episodes, unit="ep", mininterval=0.5,
               desc=f"{cfg.method.name}/{cfg.learner.name}",
               disable=not cfg.train.get("progress", True))
    try:
        while not _training_done(st, budget):
            took = _step(env, learner, st, budget)
            if took:
                bar.update(took)
                bar.set_postfix(success=f"{st.recent.mean().item():.3f}", refresh=False)
            if took and (st.episodes >= st.next_log or _training_done(st, budget)):
                now = time.perf_counter()
                row = _metrics_row(st, learner, base_time + now - session_t0, now - last_t)
                metrics.write(row)
                if on_log is not None:
                    on_log(row, learner)
                st.window_returns, st.window_success = st.window_returns[:0], st.window_success[:0]
                last_t, st.log_steps, st.log_updates = now, st.steps, learner.updates
                st.next_log = (st.episodes // budget.log_every + 1) * budget.log_every
            due = took and st.episodes >= st.next_ckpt
            if due:
                st.next_ckpt = (st.episodes // budget.ckpt_every + 1) * budget.ckpt_every
            chunk_done = (budget.episodes_per_session is not None
                          and st.episodes - session_start >= budget.episodes_per_session)
            stopping = stop.signum is not None or (chunk_done and not _training_done(st, budget))
            if stopping or (due and not _training_done(st, budget)):
                save()
            if stopping:
                return False
        save()
        st.train_time_s = base_time + time.perf_counter() - session_t0
        return True
    finally:
        bar.close()


def _metric_fields(learner) -> list[str]:
    return METRIC_FIELDS + [k for k in learner.metrics() if k not in METRIC_FIELDS]


def _open_run(cfg: DictConfig, env, learner, budget: Budget, out: Path):
    """The loop state and metrics file of a fresh or a resumed run; nothing is written before
    the checkpoint (if any) has been loaded and checked."""
    ckpt = out / CHECKPOINT
    if ckpt.exists():
        st = _restore(ckpt, cfg, env, learner, budget)
        log.info("resuming %s from episode %d (%d env steps)", out, st.episodes, st.steps)
        return st, MetricsCSV(out / "metrics.csv", _metric_fields(learner), resumed_at=st.episodes)
    present = [name for name in OUTPUTS if (out / name).exists()]
    if present:
        raise ValueError(
            f"{out} already holds outputs of another run ({', '.join(present)}) but no "
            f"{CHECKPOINT} to resume from; choose another output_dir or remove them"
        )
    st = _fresh_state(env, budget)
    (out / "config.yaml").write_text(OmegaConf.to_yaml(cfg, resolve=True))
    # A checkpoint from the first step on: a run killed before its first interval resumes too.
    save_checkpoint(ckpt, _payload(cfg, learner, env, st))
    return st, MetricsCSV(out / "metrics.csv", _metric_fields(learner))


def train(cfg: DictConfig, on_log: Callable[[dict, object], None] | None = None) -> float | None:
    """Train, evaluate and write the run's outputs; return the evaluation success rate.

    Args:
        cfg: a config composed from ``conf/config.yaml``.
        on_log: called as ``on_log(row, learner)`` after each metrics row is written (e.g. by
            ``dbelief.soak``, to measure memory).

    Returns:
        The success rate, or ``None`` where ``train.episodes_per_session`` stopped the run
        before the end (rerunning into the same run dir continues it).

    Raises:
        Interrupted: on SIGINT/SIGTERM, after the checkpoint is written.
        CheckpointError: where the run dir's checkpoint is damaged, foreign or incompatible.
    """
    budget = Budget.from_cfg(cfg)
    _logger_backend(cfg)
    if cfg.get("num_threads"):
        torch.set_num_threads(_positive_int("num_threads", cfg.num_threads))
    # Seeded once here for library parts that draw from the global generator (TorchRL's
    # EGreedyModule, a network's initial weights); a resume restores its state from the
    # checkpoint. dbelief's own draws use their own generators.
    torch.manual_seed(int(cfg.seed))
    # Everything is built (and validated) before the first step.
    env = make_env(cfg, budget.num_envs)
    eval_env = make_env(cfg, budget.eval_envs, seed=int(cfg.seed) + int(cfg.eval.seed_offset),
                        start="hall")
    learner = make_learner(cfg, env, budget.episodes)
    out = run_dir(cfg)
    st, metrics = _open_run(cfg, env, learner, budget, out)
    logger = make_logger(cfg, out)

    def on_row(row, learner):
        log_scalars(logger, "train", row, row["episodes"])
        if on_log is not None:
            on_log(row, learner)
    log.info("run dir %s: method=%s learner=%s seed=%s, %d episodes on %d envs",
             out, cfg.method.name, cfg.learner.name, cfg.seed, budget.episodes, budget.num_envs)

    with StopOnSignal() as stop:
        finished = _train_loop(cfg, env, learner, st, budget, out, metrics, stop, on_row)
    # A signal that came after the last step still stops the run (before the evaluation).
    if not finished or stop.signum is not None:
        command = resume_command(out)
        log.warning("stopped at episode %d (%d env steps); checkpoint %s. Resume with: %s",
                    st.episodes, st.steps, out / CHECKPOINT, command)
        if stop.signum is not None:
            raise Interrupted(stop.signum, out, command)
        return None

    t1 = time.perf_counter()
    result = evaluate(eval_env, learner, budget.eval_episodes)
    eval_time = time.perf_counter() - t1
    record = {
        "method": cfg.method.name,
        "learner": cfg.learner.name,
        "seed": int(cfg.seed),
        **result,
        "train_episodes": st.episodes,
        "train_env_steps": st.steps,
        "train_updates": learner.updates,
        **{f"final_{k}": v for k, v in learner.metrics().items()},
    }
    write_json(out / "eval.json", record)
    log_scalars(logger, "eval", result, st.episodes)
    write_json(out / "timing.json", {
        "train_time_s": round(st.train_time_s, 3),
        "train_env_steps_per_s": round(st.steps / max(st.train_time_s, 1e-9), 1),
        "train_updates_per_s": round(learner.updates / max(st.train_time_s, 1e-9), 1),
        "eval_time_s": round(eval_time, 3),
        "sessions": st.sessions,
    })
    log.info("eval over %d episodes: return %.2f ± %.2f, success %.3f (train %.1fs, %d sessions)",
             result["episodes"], result["mean_return"], result["return_sem"],
             result["success_rate"], st.train_time_s, st.sessions)
    return result["success_rate"]


@hydra.main(version_base="1.3", config_path=str(CONF_DIR), config_name="config")
def main(cfg: DictConfig) -> float | None:
    try:
        return train(cfg)
    except Interrupted as e:
        sys.exit(128 + e.signum)  # the shell's convention for "ended by this signal"


if __name__ == "__main__":
    main()

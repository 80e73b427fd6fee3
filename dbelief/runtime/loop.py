"""The training loop (model §7): the learner's policy acts on the transformed env, every
transition goes to the learner, completed episodes are counted, and metrics rows and
checkpoints are written on schedule; a signal stops it after the step.

The loop needs three things of the env: a TorchRL ``EnvBase`` to step (through
:class:`~dbelief.rl.rollout.Rollout`), and :class:`StatefulEnv`'s ``state()`` /
``load_state()`` for the state that lives outside the tensordict (positions, step counters,
the generator); the beliefs are in the tensordict, which the checkpoint holds.

A checkpoint holds everything the loop carries (learner, env state, the current tensordict
with its beliefs and running returns, counters, RNG states), so a resumed run takes exactly the
step that the stopped run would have taken next. The returns are counted by the env (TorchRL's
``RewardSum``, ``"episode_reward"``); the loop reads a finished episode's from its transition.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol, runtime_checkable

import torch
from tensordict import TensorDict, TensorDictBase
from tqdm.auto import tqdm

from dbelief.rl.evaluate import summarize
from dbelief.rl.finite import NonFiniteError, all_finite, check_finite
from dbelief.rl.learners.base import Learner
from dbelief.rl.rollout import RETURN_KEY, Rollout, episode_ends
from dbelief.runtime.budget import Budget
from dbelief.runtime.checkpoint import (
    CheckpointError, check_config, load_checkpoint, rng_state, save_checkpoint, set_rng_state,
)
from dbelief.runtime.selection import PolicySelector
from dbelief.runtime.signals import StopOnSignal

__all__ = ["METRIC_FIELDS", "DEMO_FIELDS", "StatefulEnv", "LoopState", "TrainingLoop", "metric_fields"]

#: The loop's own columns of metrics.csv; each learner's ``metrics()`` keys follow them.
METRIC_FIELDS = [
    "episodes", "env_steps", "mean_return", "success_rate", "updates",
    "env_steps_per_s", "updates_per_s", "wall_time_s",
]
#: Columns added for a learner that plays demonstrations (``Learner.demonstrates``): the
#: demonstration episodes completed so far, and the return and success of the interval's
#: demonstrations; ``mean_return`` and ``success_rate`` are then the learner's own episodes'.
DEMO_FIELDS = ["demo_episodes", "demo_mean_return", "demo_success_rate"]
RECENT = 500  # the learner's own episodes behind the progress bar's success rate


@runtime_checkable
class StatefulEnv(Protocol):
    """An env whose state outside the tensordict can be saved and restored exactly.

    A ``TransformedEnv`` offers its base env's methods, so a transformed ``FetchEnv`` is one.
    """

    def state(self) -> dict:
        """Tensors (and plain values) from which :meth:`load_state` continues exactly."""

    def load_state(self, state: dict) -> None:
        """Restore what :meth:`state` returned."""


def metric_fields(learner: Learner) -> list[str]:
    """The columns of metrics.csv: :data:`METRIC_FIELDS`, then the learner's metrics."""
    own = METRIC_FIELDS + (DEMO_FIELDS if learner.demonstrates else [])
    return own + [k for k in learner.metrics() if k not in own]


@dataclass
class LoopState:
    """Everything the loop carries from one step to the next. A checkpoint stores all of it, so
    a resumed run takes exactly the step that the stopped run would have taken next."""

    # observations, beliefs (the filter's state) and "episode_reward" (B, 1), each env's return
    # so far (TorchRL's RewardSum), of the current step
    td: TensorDictBase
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
    window_demo: torch.Tensor = field(default_factory=lambda: torch.zeros(0, dtype=torch.bool))
    recent: torch.Tensor = field(default_factory=lambda: torch.zeros(0))
    demo_episodes: int = 0  # of ``episodes``, those a demonstrator played

    _TENSORS = ("window_returns", "window_success", "window_demo", "recent")
    _NUMBERS = ("episodes", "steps", "next_log", "next_ckpt", "log_steps", "log_updates",
                "train_time_s", "sessions", "demo_episodes")
    # Fields that checkpoints from before they existed lack (read as no demonstrations).
    _OPTIONAL = {"window_demo": lambda d: torch.zeros(len(d["window_returns"]), dtype=torch.bool),
                 "demo_episodes": lambda d: 0}

    def to_dict(self) -> dict:
        return {"td": self.td.to_dict(), **{k: getattr(self, k) for k in self._TENSORS + self._NUMBERS}}

    @classmethod
    def from_dict(cls, d: dict, batch_size: int, device) -> LoopState:
        td = TensorDict(d["td"], batch_size=[batch_size], device=device)
        if RETURN_KEY not in td.keys() and "ep_return" in d:
            # A checkpoint from before the env counted returns kept them beside the tensordict
            # as "ep_return" (B,): the same numbers, where RewardSum reads them now.
            td.set(RETURN_KEY, d["ep_return"].reshape(batch_size, 1).to(device))
        d = {**{k: f(d) for k, f in cls._OPTIONAL.items() if k not in d}, **d}
        st = cls(td=td, **{k: d[k] for k in cls._NUMBERS if k != "sessions"},
                 **{k: d[k] for k in cls._TENSORS})
        st.sessions = int(d["sessions"]) + 1
        return st


class TrainingLoop:
    """Trains ``learner`` on ``env`` within ``budget``, checkpointing into ``checkpoint``.

    Args:
        env: the batched training env (a TorchRL env and a :class:`StatefulEnv`).
        learner: a :class:`~dbelief.rl.learners.base.Learner`.
        budget: the run's sizes.
        checkpoint: the checkpoint file.
        config: the run's resolved config (a plain dict), stored with every checkpoint and
            compared with the stored one on resume.
        on_row: called with each metrics row (``train/...`` metrics of the interval).
        progress: show a tqdm bar over episodes, labelled ``desc``.
        selector: ``train.select``'s :class:`~dbelief.runtime.selection.PolicySelector`,
            validating the greedy policy on its schedule and when training ends; its state is
            in every checkpoint. ``None``: no selection.
    """

    def __init__(self, env, learner: Learner, budget: Budget, checkpoint: Path, config: dict,
                 on_row: Callable[[dict], None] | None = None, progress: bool = True,
                 desc: str = "train", selector: PolicySelector | None = None):
        if not isinstance(env, StatefulEnv):
            raise TypeError(f"the training env must offer state() and load_state() "
                            f"(dbelief.runtime.loop.StatefulEnv); {type(env).__name__} does not")
        self.env, self.learner, self.budget = env, learner, budget
        self.checkpoint, self.config = Path(checkpoint), config
        self.on_row, self.progress, self.desc = on_row, progress, desc
        self.selector = selector
        self._saved_episodes: int | None = None  # the episodes of the last checkpoint written
        # The beliefs each step writes (the filter's keys in the env's spec), checked per step.
        self._belief_keys = [k for k in env.observation_spec.keys()
                             if isinstance(k, str) and k.startswith("belief_")]

    # ------------------------------------------------------------------ state
    def start_state(self) -> LoopState:
        """A fresh run's state (the env is reset). Save it at once, so that a run killed
        before its first interval resumes too."""
        return LoopState(td=self.env.reset(), next_log=self.budget.log_every, next_ckpt=self.budget.ckpt_every)

    def save(self, st: LoopState, train_time_s: float = 0.0) -> None:
        """Checkpoint ``st``; ``train_time_s`` is the training wall time of all sessions."""
        self._saved_episodes = st.episodes
        learner = self.learner
        save_checkpoint(self.checkpoint, {
            "config": self.config,
            "learner_class": f"{type(learner).__module__}.{type(learner).__qualname__}",
            "learner": learner.state_dict(),
            "env": self.env.state(),
            "loop": {**st.to_dict(), "train_time_s": train_time_s},
            "rng": rng_state(),
            "episodes": st.episodes,
            "env_steps": st.steps,
            "select": None if self.selector is None else self.selector.state_dict(),
        })

    def resume(self, ignore=()) -> LoopState:
        """Load the checkpoint into the env and the learner and return the loop state it holds.

        Args:
            ignore: dotted config keys that may differ from the checkpoint's.

        Raises:
            CheckpointError: (before anything is changed on disk) where the checkpoint is
                damaged, foreign or from an incompatible config.
        """
        ckpt = load_checkpoint(self.checkpoint)
        check_config(self.checkpoint, ckpt, self.config, ignore=ignore)
        try:
            self.learner.load_state_dict(ckpt["learner"])
            self.env.load_state(ckpt["env"])
            st = LoopState.from_dict(ckpt["loop"], self.budget.num_envs, self.env.device)
            set_rng_state(ckpt["rng"])
            if self.selector is not None:
                self.selector.load_state_dict(ckpt["select"])
            self._saved_episodes = st.episodes
        except (KeyError, TypeError, ValueError, RuntimeError, AttributeError) as e:
            raise CheckpointError(
                f"{self.checkpoint} does not fit this run ({type(e).__name__}: {e})") from None
        return st

    # ------------------------------------------------------------------ the loop
    def _count(self, st: LoopState, transition) -> int:
        """Count the episodes the transition ended (up to the budget), with their returns
        (the env's ``("next", "episode_reward")``); return how many."""
        done, returns, success = episode_ends(transition)
        if not bool(done.any()):
            return 0
        take = min(int(done.sum()), self.budget.episodes - st.episodes)
        rets = returns[done][:take].cpu()
        succ = success[done][:take].cpu()
        demo = transition.get("demo", None)
        demo = (torch.zeros(take, dtype=torch.bool) if demo is None
                else demo.reshape(done.shape)[done][:take].cpu())
        st.window_returns = torch.cat([st.window_returns, rets])
        st.window_success = torch.cat([st.window_success, succ])
        st.window_demo = torch.cat([st.window_demo, demo])
        st.recent = torch.cat([st.recent, succ[~demo].float()])[-RECENT:]
        st.episodes += take
        st.demo_episodes += int(demo.sum())
        self.learner.set_progress(st.episodes)
        return take

    def _row(self, st: LoopState, elapsed: float, interval_s: float) -> dict:
        learner = self.learner
        own, demo = ~st.window_demo, st.window_demo
        row = summarize(st.window_returns[own], st.window_success[own])
        if learner.demonstrates:
            shown = summarize(st.window_returns[demo], st.window_success[demo])
            row.update(demo_episodes=st.demo_episodes, demo_mean_return=shown["mean_return"],
                       demo_success_rate=shown["success_rate"])
        row.update(learner.metrics())
        dt = max(interval_s, 1e-9)
        row.update(episodes=st.episodes, env_steps=st.steps, wall_time_s=round(elapsed, 3),
                   updates=learner.updates,
                   env_steps_per_s=round((st.steps - st.log_steps) / dt, 1),
                   updates_per_s=round((learner.updates - st.log_updates) / dt, 1))
        return row

    def postfix(self, st: LoopState) -> dict[str, str]:
        """The progress bar's figures: the success rate of the learner's own recent episodes
        (``n/a`` while only demonstrations have ended), and the demonstrations so far."""
        success = f"{st.recent.mean().item():.3f}" if len(st.recent) else "n/a"
        return {"success": success, **({"demos": str(st.demo_episodes)}
                                        if self.learner.demonstrates else {})}

    def _check_beliefs(self, transition) -> None:
        """Raise :class:`~dbelief.rl.finite.NonFiniteError` naming the belief key where a
        belief the step wrote holds a NaN or an inf (one host read per step)."""
        nxt, keys = transition.get("next"), self._belief_keys
        if keys and not all_finite(nxt.get(k) for k in keys):
            for k in keys:
                check_finite(k, nxt.get(k))

    def run(self, st: LoopState, stop: StopOnSignal) -> bool:
        """Step until the budget is spent (True) or a stop is asked for (False): a signal, or
        ``episodes_per_session`` episodes in this session. Either way the checkpoint on disk
        is then this state's; ``st.train_time_s`` becomes the total training time."""
        budget, learner = self.budget, self.learner
        rollout = Rollout(self.env, learner.policy, td=st.td)
        session_t0 = last_t = time.perf_counter()
        base_time, session_start = st.train_time_s, st.episodes

        def save():
            self.save(st, base_time + time.perf_counter() - session_t0)

        bar = tqdm(total=budget.episodes, initial=st.episodes, unit="ep", mininterval=0.5,
                   desc=self.desc, disable=not self.progress)
        try:
            while not budget.spent(st.episodes, st.steps):
                transition = rollout.step()
                try:
                    self._check_beliefs(transition)
                    learner.update(transition)
                except NonFiniteError as e:
                    # Nothing of this step is saved: the checkpoint on disk stays the last
                    # good state, and the run resumes from it.
                    raise NonFiniteError(
                        f"training stopped at env step {st.steps + budget.num_envs} (episode "
                        f"{st.episodes}): {e}; {self.checkpoint} holds the last good state "
                        f"(episode {self._saved_episodes}) and resumes") from None
                st.td = rollout.td
                st.steps += budget.num_envs
                took = self._count(st, transition)
                if took:
                    bar.update(took)
                    bar.set_postfix(refresh=False, **self.postfix(st))
                spent = budget.spent(st.episodes, st.steps)
                # train.select: before this step's checkpoint, so a resume does not validate again.
                if self.selector is not None and (took or spent) and self.selector.due(st.episodes, spent):
                    self.selector.validate(learner, st.episodes)
                # The last row comes when the budget is spent, also where train.max_env_steps
                # ends it at a step that ended no episode: the episodes since the last row are
                # in it (with none, there is nothing to summarize).
                if (took and st.episodes >= st.next_log) or (spent and len(st.window_returns)):
                    now = time.perf_counter()
                    row = self._row(st, base_time + now - session_t0, now - last_t)
                    if self.on_row is not None:
                        self.on_row(row)
                    st.window_returns, st.window_success = st.window_returns[:0], st.window_success[:0]
                    st.window_demo = st.window_demo[:0]
                    last_t, st.log_steps, st.log_updates = now, st.steps, learner.updates
                    st.next_log = (st.episodes // budget.log_every + 1) * budget.log_every
                due = took and st.episodes >= st.next_ckpt
                if due:
                    st.next_ckpt = (st.episodes // budget.ckpt_every + 1) * budget.ckpt_every
                chunk_done = (budget.episodes_per_session is not None
                              and st.episodes - session_start >= budget.episodes_per_session)
                stopping = stop.signum is not None or (chunk_done and not spent)
                if stopping or (due and not spent):
                    save()
                if stopping:
                    return False
            save()
            st.train_time_s = base_time + time.perf_counter() - session_t0
            return True
        finally:
            bar.close()

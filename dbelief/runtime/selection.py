"""Choosing the policy by held-out episodes (``train.select``, docs/model.md §7g).

A value-based learner's greedy policy changes from one update to the next, and the last one is
not the best one: on RockSample(7, 8) a DQN run's greedy return moved between 19.1 and 20.4 from
one thousand training episodes to the next (docs/results_rocksample.md, "DQN, backup at
evaluation, chosen by held-out episodes").
:class:`PolicySelector` validates the greedy policy on a schedule, on episodes of their own
seed, and keeps the best one for the final evaluation, as a "keep the best model" callback does.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Mapping
from pathlib import Path

import torch

from omegaconf import DictConfig

from dbelief._files import atomic_write
from dbelief.rl.builders import add_env_transforms, belief_transform, make_env
from dbelief.rl.evaluate import evaluate
from dbelief.rl.learners.base import Learner
from dbelief.runtime.budget import integer, optional_positive_int, positive_int

__all__ = ["METRICS", "PolicySelector", "VALIDATION_CSV", "selector_from_cfg"]

log = logging.getLogger(__name__)

#: The ``eval.json`` keys ``train.select.metric`` may name (``auto``: the discounted return where
#: the env reports one, else the return).
METRICS = ("auto", "mean_return", "success_rate", "mean_discounted_return")
#: The run dir's record of every validation.
VALIDATION_CSV = "validation.csv"


class PolicySelector:
    """Every ``every`` training episodes, and once more when training ends, runs the learner's
    greedy policy on the same ``episodes`` validation episodes, and keeps a copy of the policy
    (:meth:`~dbelief.rl.learners.base.Learner.policy_state`) that scored best on ``metric``
    (the earliest among equals). :meth:`restore` puts that copy into the learner for the final
    evaluation.

    The validation env has a seed of its own (``seed + train.select.seed_offset``), so its
    episodes are neither training nor evaluation episodes, and it is put back in its first state
    before every validation, so every candidate meets the same episodes. The global generators
    and the learner's own (:meth:`~dbelief.rl.learners.base.Learner.generators`) are put back
    as they were, so a run with selection trains exactly as one without (the same updates, the
    same last policy). The time spent validating counts in the training's wall time
    (``timing.json``'s ``train_time_s``; ``validate_time_s`` says how much of it).

    Args:
        env: the validation env (one episode per env is fastest; it needs ``state()`` and
            ``load_state()``, as the training env does).
        every: training episodes between validations (>= 1).
        episodes: validation episodes (>= 1).
        metric: one of :data:`METRICS`.
        before: called before each validation (``learner.train_belief``: copy the trained
            belief into the validation env).
        csv_path: where to write :data:`VALIDATION_CSV` after each validation (``None``: not
            written).

    Measured (docs/results_rocksample.md, 3 seeds, DQN with the self-loop backup where greedy,
    500 validation episodes every 500 of 6,000 training episodes): RockSample(11, 11) 20.44
    against 18.96 for the last policy, RockSample(7, 8) 20.11 against 19.96; 7–9 s of
    validating in 281–308 s of training on RS(7, 8), 28–29 s in 463–482 s on RS(11, 11).

    State (:meth:`state_dict`, in the run's checkpoint): the next validation's episode count,
    the best value and its episode count, the best policy's copy, every validation's
    ``(episodes, value)`` and the seconds spent validating.
    """

    def __init__(self, env, every: int, episodes: int, metric: str = "auto",
                 before: Callable[[], None] | None = None, csv_path: Path | None = None):
        if metric not in METRICS:
            raise ValueError(f"train.select.metric must be one of {METRICS}, got {metric!r}")
        discounted = float(getattr(getattr(env, "base_env", env), "discount", 1.0)) < 1.0
        if metric == "mean_discounted_return" and not discounted:
            raise ValueError("train.select.metric=mean_discounted_return needs an env with a "
                             "discount below 1 (env=rocksample); this one reports mean_return")
        self.metric = ("mean_discounted_return" if discounted else "mean_return") if metric == "auto" else metric
        self.env, self.every, self.episodes, self.before = env, int(every), int(episodes), before
        self.csv_path = csv_path
        self._first = env.state()
        self.next_at = self.every
        self.best_value: float | None = None
        self.best_episodes: int | None = None
        self.best_policy: dict | None = None
        self.history: list[list] = []   # [episodes, value] per validation
        self.time_s = 0.0

    def due(self, episodes: int, final: bool) -> bool:
        """Whether to validate at ``episodes`` training episodes (``final``: training is over,
        validated unless it already was at this count)."""
        if final:
            return not self.history or self.history[-1][0] != episodes
        return episodes >= self.next_at

    @torch.no_grad()
    def validate(self, learner: Learner, episodes: int) -> float:
        """Run the greedy policy on the validation episodes; keep it where it is the best so
        far. Returns its value."""
        t0 = time.perf_counter()
        if self.before is not None:
            self.before()
        self.env.load_state(self._first)
        # The global generators (CPU, and the env's GPU) and the learner's own come back as
        # they were: a greedy policy may still draw (the tabular learner's random tie-break).
        own = [(g, g.get_state()) for g in learner.generators()]
        devices = [self.env.device] if torch.device(self.env.device).type == "cuda" else []
        with torch.random.fork_rng(devices=devices):
            value = float(evaluate(self.env, learner.policy, self.episodes)[self.metric])
        for g, state in own:
            g.set_state(state)
        if self.best_value is None or value > self.best_value:
            self.best_value, self.best_episodes = value, int(episodes)
            self.best_policy = learner.policy_state()
        self.history.append([int(episodes), value])
        self.next_at = (episodes // self.every + 1) * self.every
        self.time_s += time.perf_counter() - t0
        if self.csv_path is not None:
            self.write_csv(self.csv_path)
        log.info("validation at episode %d: %s %.3f (best %.3f, episode %d)", episodes, self.metric,
                 value, self.best_value, self.best_episodes)
        return value

    def restore(self, learner: Learner) -> None:
        """Put the best policy's copy into ``learner`` (nothing where none was validated)."""
        if self.best_policy is not None:
            learner.load_policy_state(self.best_policy)

    def record(self) -> dict:
        """What ``eval.json`` says of the choice: the metric, the chosen policy's episodes and
        validation value, the last policy's, and the validations' count."""
        return {"select_metric": self.metric, "selected_at_episode": self.best_episodes,
                "selected_validation_value": self.best_value,
                "last_validation_value": self.history[-1][1] if self.history else None,
                "validations": len(self.history)}

    def write_csv(self, path: Path) -> None:
        """``validation.csv``: one row per validation (episodes, value, whether it was the best
        so far)."""
        def write(f):
            lines = [f"episodes,{self.metric},best_so_far"]
            best = None
            for ep, v in self.history:
                new = best is None or v > best
                best = v if new else best
                lines.append(f"{ep},{v!r},{int(new)}")
            f.write(("\n".join(lines) + "\n").encode())
        atomic_write(path, write)

    def state_dict(self) -> dict:
        return {"next_at": self.next_at, "best_value": self.best_value, "best_episodes": self.best_episodes,
                "best_policy": self.best_policy, "history": [list(h) for h in self.history],
                "time_s": self.time_s, "metric": self.metric}

    def load_state_dict(self, state: dict) -> None:
        if state.get("metric") != self.metric:
            raise ValueError(f"checkpoint chose its policy by {state.get('metric')!r}, this run by {self.metric!r}")
        self.next_at, self.best_value = int(state["next_at"]), state["best_value"]
        self.best_episodes, self.best_policy = state["best_episodes"], state["best_policy"]
        self.history = [[int(e), float(v)] for e, v in state["history"]]
        self.time_s = float(state["time_s"])


def selector_from_cfg(cfg: DictConfig, learner: Learner, return_state: bool = False) -> PolicySelector | None:
    """``train.select``'s selector for ``learner``, with its validation env (``select.episodes``
    envs, one episode each, seeded ``seed + select.seed_offset``, starting where the evaluation
    starts: memory for that many envs); ``None`` where ``train.select.every`` is null (the
    default: the last policy is evaluated). The keys' defaults are conf/config.yaml's. Every
    key is checked here, before the run dir is made: an offset equal to the evaluation's (or 0,
    the training seed's) is refused."""
    node = cfg.train.get("select")
    if node is None:
        return None
    if not isinstance(node, Mapping):
        raise ValueError(f"train.select must hold every, episodes, seed_offset and metric, got {node!r} "
                         "(train.select.every=N turns it on)")
    for key in ("every", "episodes"):
        if isinstance(node.get(key), bool):
            raise ValueError(f"train.select.{key} must be an integer >= 1, got {node.get(key)!r}")
    every = optional_positive_int("train.select.every", node.get("every"))
    if every is None:
        return None
    episodes = positive_int("train.select.episodes", node.get("episodes"))
    offset = integer("train.select.seed_offset", node.get("seed_offset"))
    if offset == integer("eval.seed_offset", cfg.eval.seed_offset) or offset == 0:
        raise ValueError(f"train.select.seed_offset={offset} would validate on the "
                         f"{'evaluation' if offset else 'training'} episodes; choose another offset")
    # One env per episode (one batched pass); which episodes they are depends on that count.
    env = make_env(cfg, episodes, seed=integer("seed", cfg.seed) + offset, start="hall",
                   return_state=return_state)
    add_env_transforms(env, learner)
    trained = getattr(learner, "belief", None)

    def before():  # learner.train_belief: validate with the belief it trains
        belief_transform(env).update.load_state_dict(trained.update.state_dict())

    return PolicySelector(env, every, episodes, node.get("metric"),
                          before=before if trained is not None else None)

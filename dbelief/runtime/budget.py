"""The validated sizes of a training run (``train.*``, ``eval.*`` in ``conf/config.yaml``)."""

from __future__ import annotations

from dataclasses import dataclass

from omegaconf import DictConfig

__all__ = ["Budget", "positive_int", "optional_positive_int", "integer", "boolean"]


def positive_int(name: str, value, minimum: int = 1) -> int:
    """``value`` if it is an integer ``>= minimum``, else a ``ValueError`` naming ``name``."""
    if not (isinstance(value, int) and value >= minimum):
        raise ValueError(f"{name} must be an integer >= {minimum}, got {value!r}")
    return value


def integer(name: str, value) -> int:
    """``value`` if it is an integer (a bool is not), else a ``ValueError`` naming ``name``;
    e.g. ``seed=abc`` on the command line arrives here as the string ``'abc'``."""
    if isinstance(value, bool) or not isinstance(value, int):
        raise ValueError(f"{name} must be an integer, got {value!r}")
    return value


def boolean(name: str, value) -> bool:
    """``value`` if it is ``true`` or ``false``, else a ``ValueError`` naming ``name``."""
    if not isinstance(value, bool):
        raise ValueError(f"{name} must be true or false, got {value!r}")
    return value


def optional_positive_int(name: str, value) -> int | None:
    return None if value is None else positive_int(name, value)


@dataclass(frozen=True)
class Budget:
    """How long a run trains, how often it logs and checkpoints, and how it evaluates."""

    episodes: int  # training episodes (completed, all envs together); 0: evaluate at once
    num_envs: int  # envs stepped together
    log_every: int  # episodes between metrics rows
    ckpt_every: int  # episodes between checkpoints
    eval_episodes: int
    eval_envs: int  # at most eval_episodes
    episodes_per_session: int | None  # stop (checkpoint, no evaluation) after this many
    max_env_steps: int | None  # end training after this many env steps

    @classmethod
    def from_cfg(cls, cfg: DictConfig) -> Budget:
        t, e = cfg.train, cfg.eval
        eval_episodes = positive_int("eval.episodes", e.episodes)
        return cls(
            # 0: a learner that needs no training (a planner) goes straight to evaluation.
            episodes=positive_int("train.episodes", t.episodes, minimum=0),
            num_envs=positive_int("train.num_envs", t.num_envs),
            log_every=positive_int("train.log_interval", t.log_interval),
            ckpt_every=positive_int("train.checkpoint_interval", t.checkpoint_interval),
            eval_episodes=eval_episodes,
            eval_envs=min(positive_int("eval.num_envs", e.num_envs), eval_episodes),
            episodes_per_session=optional_positive_int(
                "train.episodes_per_session", t.get("episodes_per_session")),
            max_env_steps=optional_positive_int("train.max_env_steps", t.get("max_env_steps")),
        )

    def spent(self, episodes: int, env_steps: int) -> bool:
        """Whether training is over after ``episodes`` episodes and ``env_steps`` steps."""
        return episodes >= self.episodes or (
            self.max_env_steps is not None and env_steps >= self.max_env_steps)

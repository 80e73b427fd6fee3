"""A saved run (a run dir of ``python -m dbelief.train``) opened again: its config and the
learner of its checkpoint, for ``python -m dbelief.evaluate`` and ``python -m dbelief.render``.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from omegaconf import DictConfig, OmegaConf

from dbelief.rl.builders import make_learner
from dbelief.runtime.budget import Budget
from dbelief.runtime.checkpoint import CheckpointError, load_checkpoint
from dbelief.runtime.rundir import CHECKPOINT

__all__ = ["SavedRun"]


class SavedRun:
    """The run in ``path``: :attr:`cfg` (its ``config.yaml``, with ``overrides`` applied) and
    :attr:`checkpoint` (its ``checkpoint.pt``, loaded).

    Args:
        path: the run dir (or its ``checkpoint.pt``).
        overrides: dotted ``key=value`` strings; each key must exist in the run's config.

    Raises:
        CheckpointError: no ``config.yaml`` or no readable checkpoint in ``path``.
        ValueError: an override that is not ``key=value`` or names an unknown key.
    """

    def __init__(self, path, overrides: Sequence[str] = ()):
        path = Path(path).expanduser()
        self.path = path.parent if path.suffix == ".pt" else path
        config = self.path / "config.yaml"
        if not config.is_file():
            raise CheckpointError(f"{self.path} is not a run dir of dbelief.train: no config.yaml")
        cfg = OmegaConf.load(config)
        bad = [o for o in overrides if "=" not in o or o.startswith("=")]
        if bad:
            raise ValueError(f"overrides must be key=value, got {bad}")
        missing = object()
        for o in overrides:
            key = o.split("=", 1)[0]
            if OmegaConf.select(cfg, key, default=missing) is missing:
                raise ValueError(f"override {o!r}: the run's config has no key {key!r}")
        self.cfg: DictConfig = OmegaConf.merge(cfg, OmegaConf.from_dotlist(list(overrides)))
        self.overrides = list(overrides)
        self.checkpoint = load_checkpoint(self.path / CHECKPOINT)

    def learner(self, env):
        """The run's learner for ``env`` (any env of the run's map and belief keys), restored
        from the checkpoint: trained Q-table or networks, counters and generators.

        Raises:
            CheckpointError: where the checkpoint holds another learner or does not load.
        """
        learner = make_learner(self.cfg, env, Budget.from_cfg(self.cfg).episodes)
        saved = self.checkpoint.get("learner_class")
        built = f"{type(learner).__module__}.{type(learner).__qualname__}"
        if saved != built:
            raise CheckpointError(f"{self.path / CHECKPOINT} holds a {saved} learner; the config builds {built}")
        try:
            learner.load_state_dict(self.checkpoint["learner"])
        except (KeyError, TypeError, ValueError, RuntimeError, AttributeError) as e:
            raise CheckpointError(f"{self.path / CHECKPOINT} does not fit the run's learner "
                                  f"({type(e).__name__}: {e})") from None
        return learner

"""The training command: ``python -m dbelief.train method=proposed learner=tabular``.

A thin ``@hydra.main`` around :func:`dbelief.rl.training.train`, which trains, evaluates and
writes the run dir (``config.yaml``, ``metrics.csv``, ``checkpoint.pt``, ``eval.json``,
``timing.json``). Returns the evaluation success rate, so Hydra sweepers can optimize it. On
SIGINT or SIGTERM the run checkpoints, logs the command that resumes it, and exits with
``128 + signal``. A run that writes elsewhere than Hydra's run dir (``train.resume``,
``output_dir``), or one refused before it wrote anything (a bad config value), leaves no
Hydra run dir behind.
"""

from __future__ import annotations

import sys

import hydra
from omegaconf import DictConfig

from dbelief.rl.training import train
from dbelief.runtime.paths import CONF_DIR
from dbelief.runtime.rundir import hydra_dir, remove_if_stray
from dbelief.runtime.signals import Interrupted

__all__ = ["main", "train"]


@hydra.main(version_base="1.3", config_path=str(CONF_DIR), config_name="config")
def main(cfg: DictConfig) -> float | None:
    try:
        metrics = train(cfg)
    except Interrupted as e:
        sys.exit(128 + e.signum)  # the shell's convention for "ended by this signal"
    finally:
        remove_if_stray(hydra_dir())
    return None if metrics is None else metrics["success_rate"]


if __name__ == "__main__":
    main()

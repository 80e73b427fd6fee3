"""Fit belief parameters by gradient descent from trajectories: ``python -m dbelief.fit``.

A thin ``@hydra.main`` around :func:`dbelief.rl.fitting.fit`: it records trajectories from a
behaviour policy (or loads ``fit.data``) and, by truncated back-propagation through time,
maximizes the log-likelihood of the true ``x, y, l`` under the belief (``fit.loss=state``) or
the predictive log-likelihood of each observation, with no true state (``fit.loss=observation``,
model §3d), for the factored or the projected filter (the ``filter`` config group). Writes ``config.yaml``,
``trajectories.pt``, ``fit.json``, ``knowledge.json`` and ``params.pt`` (factored: load it with
``method=learned method.params=PATH``) or ``knowledge.pt`` + ``knowledge.png`` (projected) into
the run dir. Returns the best validation loss (nats per step), for Hydra sweepers.

    python -m dbelief.fit fit.loss=observation fit.knowledge_init=uniform filter=projected
"""

from __future__ import annotations

import hydra
from omegaconf import DictConfig

from dbelief.rl.fitting import fit
from dbelief.runtime.paths import CONF_DIR

__all__ = ["main", "fit"]


@hydra.main(version_base="1.3", config_path=str(CONF_DIR), config_name="fit")
def main(cfg: DictConfig) -> float:
    return fit(cfg)["val_nll"]


if __name__ == "__main__":
    main()

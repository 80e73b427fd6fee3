"""Fit belief parameters by gradient descent from trajectories: ``python -m dbelief.fit``.

A thin ``@hydra.main`` around :func:`dbelief.rl.fitting.fit`: it records trajectories with the
true state from a behaviour policy (or loads ``fit.data``), maximizes the log-likelihood of the
true ``x, y, l`` under the revised belief by truncated back-propagation through time, and
writes ``config.yaml``, ``trajectories.pt``, ``params.pt`` (load it with ``method=learned
method.params=PATH``), ``fit.json`` and ``knowledge.json`` into the run dir. Returns the best
validation NLL (nats per step), for Hydra sweepers.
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

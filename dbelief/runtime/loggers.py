"""TorchRL's experiment loggers (``logger.backend``: ``tensorboard``, ``wandb``), mirrors of the
run's ``metrics.csv`` (the record, which every run writes: :class:`~dbelief.runtime.metrics.MetricsSink`)."""

from __future__ import annotations

from pathlib import Path

from omegaconf import DictConfig

__all__ = ["LOGGER_BACKENDS", "logger_backend", "make_logger", "log_scalars"]

#: TorchRL's loggers a run can mirror its metrics to. ``csv`` is accepted too and means
#: ``metrics.csv`` itself (no mirror, as ``null``): a run's CSV is its own file, so TorchRL's CSV
#: logger would only write the same rows a second time (and runs saved with the old default
#: ``logger.backend: csv`` still resume).
LOGGER_BACKENDS = ("tensorboard", "wandb")


def logger_backend(cfg: DictConfig) -> str | None:
    """The validated ``logger.backend``: ``tensorboard`` or ``wandb``, or ``None`` for no mirror
    (``null``, the default, and ``csv``: metrics.csv alone).

    Raises:
        ValueError: naming ``logger.backend`` and the choices.
    """
    backend = (cfg.get("logger") or {}).get("backend")
    if backend in (None, "", "csv"):
        return None
    if backend not in LOGGER_BACKENDS:
        raise ValueError(f"logger.backend must be one of {LOGGER_BACKENDS}, csv (metrics.csv alone) "
                         f"or null, got {backend!r}")
    return backend


def make_logger(cfg: DictConfig, out: Path):
    """TorchRL's logger for ``logger.backend`` (``tensorboard``, ``wandb``; ``None`` for
    ``null``/``csv``), writing under ``<run dir>/logs`` into an experiment named
    ``<method>_<learner>_seed<seed>``."""
    from torchrl.record.loggers import get_logger

    spec = cfg.get("logger") or {}
    backend = logger_backend(cfg)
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
    """Every number of ``row`` as the scalar ``<prefix>/<key>`` at ``step`` (no-op without a
    logger), flushed to disk: TensorBoard's writer otherwise holds events for up to two
    minutes, and a short run (or one killed) would leave its event file empty."""
    if logger is None:
        return
    for k, v in row.items():
        if isinstance(v, (int, float)) and not isinstance(v, bool):
            logger.log_scalar(f"{prefix}/{k}", float(v), step=step)
    flush = getattr(getattr(logger, "experiment", None), "flush", None)
    if callable(flush):
        flush()

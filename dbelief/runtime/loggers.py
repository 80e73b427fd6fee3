"""TorchRL's experiment loggers (``logger.backend``), beside the run's own ``metrics.csv``."""

from __future__ import annotations

from pathlib import Path

from omegaconf import DictConfig

__all__ = ["LOGGER_BACKENDS", "logger_backend", "make_logger", "log_scalars"]

LOGGER_BACKENDS = ("csv", "tensorboard", "wandb")


def logger_backend(cfg: DictConfig) -> str | None:
    """The validated ``logger.backend`` (``None``: no logger)."""
    backend = (cfg.get("logger") or {}).get("backend")
    if backend and backend not in LOGGER_BACKENDS:
        raise ValueError(f"logger.backend must be one of {LOGGER_BACKENDS} or null, got {backend!r}")
    return backend or None


def make_logger(cfg: DictConfig, out: Path):
    """TorchRL's logger for ``logger.backend`` (``csv``, ``tensorboard``, ``wandb``, or null for
    none), writing under ``<run dir>/logs`` into an experiment named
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
        logger = get_logger(backend, logger_name=str(out / "logs"), experiment_name=name, **kwargs)
    except ImportError as e:
        raise ValueError(
            f"logger.backend={backend} needs its package ({e}); install it with "
            f"pip install -e '.[{backend}]'"
        ) from None
    # TorchRL's CSV logger makes videos/ and texts/ up front; a run logs scalars only, so
    # they would stay empty. (It makes them again if something logs a video or a text.)
    log_dir = getattr(getattr(logger, "experiment", None), "log_dir", None)
    for sub in ("videos", "texts"):
        path = Path(str(log_dir)) / sub if log_dir else None
        if path is not None and path.is_dir() and not any(path.iterdir()):
            path.rmdir()
    return logger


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

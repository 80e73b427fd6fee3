"""Where a run writes (its run dir), and the command line that continues it."""

from __future__ import annotations

import shlex
from pathlib import Path

from omegaconf import DictConfig

from dbelief.runtime.checkpoint import CheckpointError

__all__ = ["CHECKPOINT", "run_dir", "resume_command"]

CHECKPOINT = "checkpoint.pt"


def run_dir(cfg: DictConfig) -> Path:
    """The run's output folder, created: ``train.resume`` (the run being continued, which must
    hold a checkpoint), else ``cfg.output_dir``, else Hydra's run dir (never the working
    directory)."""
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
            raise ValueError("output_dir must be set when a run starts outside @hydra.main")
        path = Path(HydraConfig.get().runtime.output_dir)
    path.mkdir(parents=True, exist_ok=True)
    return path


def resume_command(out: Path, command: str = "python -m dbelief.train") -> str:
    """The command line that continues the run in ``out``: ``command`` with the same Hydra
    overrides and ``train.resume=<out>``."""
    from hydra.core.hydra_config import HydraConfig

    if not HydraConfig.initialized():
        return f"train(cfg) with this run's config and train.resume={out}"
    overrides = [o for o in HydraConfig.get().overrides.task
                 if not o.lstrip("+~").startswith("train.resume=")]
    return " ".join([command, *map(shlex.quote, overrides), shlex.quote(f"train.resume={out}")])

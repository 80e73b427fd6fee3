"""Where a run writes (its run dir), its log file, and the command line that continues it.

``@hydra.main`` creates a run dir (``.hydra/`` and an empty ``train.log``) before the run's
code starts. Where the run writes elsewhere (``train.resume``, ``output_dir``) its log follows
it (:func:`log_into`), and a Hydra dir that holds nothing of a run is removed when the command
ends (:func:`remove_if_stray`), so a config refused by validation leaves no run dir behind.
"""

from __future__ import annotations

import logging
import shlex
import shutil
from pathlib import Path

from omegaconf import DictConfig

from dbelief.runtime.checkpoint import CheckpointError

__all__ = ["CHECKPOINT", "run_dir", "run_path", "resumes", "resume_command", "hydra_dir", "log_into", "remove_if_stray"]

CHECKPOINT = "checkpoint.pt"


def run_dir(cfg: DictConfig) -> Path:
    """The run's output folder, created: ``train.resume`` (the run being continued, which must
    hold a checkpoint), else ``cfg.output_dir``, else Hydra's run dir (never the working
    directory)."""
    path = run_path(cfg)
    path.mkdir(parents=True, exist_ok=True)
    return path


def resumes(cfg: DictConfig) -> Path | None:
    """The run dir that ``cfg`` continues (:func:`run_path`, where it holds a checkpoint:
    ``train.resume``, or an ``output_dir`` / Hydra run dir that a run wrote before), else
    ``None`` (a fresh run)."""
    path = run_path(cfg)
    return path if (path / CHECKPOINT).is_file() else None


def run_path(cfg: DictConfig) -> Path:
    """Where the run writes (:func:`run_dir`), not created; checks ``train.resume``."""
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
    return path


def resume_command(out: Path, command: str = "python -m dbelief.train") -> str:
    """The command line that continues the run in ``out``: ``command train.resume=<out>`` (the
    command takes the run's own saved config, :func:`dbelief.runtime.saved_run.resumed_config`)."""
    from hydra.core.hydra_config import HydraConfig

    if not HydraConfig.initialized():
        return f"train(cfg) with this run's config and train.resume={out}"
    return " ".join([command, shlex.quote(f"train.resume={out}")])


def hydra_dir() -> Path | None:
    """The run dir that ``@hydra.main`` created for this job (``None`` outside it)."""
    from hydra.core.hydra_config import HydraConfig

    if not HydraConfig.initialized():
        return None
    return Path(HydraConfig.get().runtime.output_dir)


def log_into(out: Path) -> None:
    """Send the log file that Hydra opened in its own run dir to ``out`` instead (appending to
    the ``train.log`` that a resumed run already has); Hydra's ``.hydra/`` moves along when
    ``out`` has none. No-op outside ``@hydra.main`` or when ``out`` is Hydra's dir."""
    hdir = hydra_dir()
    if hdir is None or hdir.resolve() == Path(out).resolve():
        return
    root = logging.getLogger()
    for old in list(root.handlers):
        if isinstance(old, logging.FileHandler) and Path(old.baseFilename).parent == hdir.resolve():
            new = logging.FileHandler(Path(out) / Path(old.baseFilename).name, mode="a")
            new.setLevel(old.level)
            new.setFormatter(old.formatter)
            for f in old.filters:
                new.addFilter(f)
            root.removeHandler(old)
            old.close()
            root.addHandler(new)
    if (hdir / ".hydra").is_dir() and not (Path(out) / ".hydra").exists():
        shutil.move(str(hdir / ".hydra"), str(Path(out) / ".hydra"))


def remove_if_stray(path: Path | None, logged: bool = False) -> bool:
    """Remove ``path`` if it holds only what ``@hydra.main`` writes when a job starts (``.hydra/``
    and empty ``*.log`` files; with ``logged``, ``*.log`` files of any size) or nothing at all:
    a run that was refused (``logged``: whatever it logged before it was refused went to the
    terminal too), or one that wrote into another dir. The folders above it that Hydra made
    for it (``outputs/render/``) go too where that leaves them empty, up to the working
    directory. Returns whether it was removed."""
    if path is None or not path.is_dir():
        return False
    for p in path.iterdir():
        stray = (p.name == ".hydra" and p.is_dir()) or (
            p.suffix == ".log" and p.is_file() and (logged or p.stat().st_size == 0))
        if not stray:
            return False
    shutil.rmtree(path)
    cwd = Path.cwd().resolve()
    parent = path.resolve().parent
    while parent != cwd and cwd in parent.parents and not any(parent.iterdir()):
        parent.rmdir()
        parent = parent.parent
    return True

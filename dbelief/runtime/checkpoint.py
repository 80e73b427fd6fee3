"""Atomic checkpoint files: written to a temporary file beside the target, then renamed, so a
crash mid-write never leaves a half-written checkpoint in place (issue 7).

A checkpoint is a dict of tensors, numbers, strings, lists and dicts, loaded with
``torch.load(weights_only=True)``: a learner's ``state_dict()`` must be made of those (a replay
buffer as tensors, an optimizer's ``state_dict()``), never of pickled objects, so that opening a
foreign file cannot run code.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import torch

__all__ = ["save_checkpoint", "load_checkpoint", "config_differences", "CheckpointError", "FORMAT"]

FORMAT = "dbelief-checkpoint-v1"


class CheckpointError(ValueError):
    """A checkpoint that is missing, truncated, foreign or incompatible."""


def atomic_write(path: Path, write) -> None:
    """Call ``write(file)`` on a temporary file in ``path``'s folder, then rename it to ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def save_checkpoint(path, payload: dict) -> None:
    """Save ``payload`` (tensors, dicts, numbers) atomically, tagged with :data:`FORMAT`."""
    atomic_write(Path(path), lambda f: torch.save({"format": FORMAT, **payload}, f))


def load_checkpoint(path) -> dict:
    """Load a checkpoint written by :func:`save_checkpoint`.

    Raises:
        CheckpointError: if the file is missing, unreadable (truncated, corrupt) or not a dbelief
            checkpoint.
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"no checkpoint at {path}")
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # torch raises several types for damaged files
        raise CheckpointError(f"checkpoint {path} is unreadable (truncated or corrupt): {e}") from None
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        found = data.get("format") if isinstance(data, dict) else type(data).__name__
        raise CheckpointError(
            f"{path} is not a dbelief checkpoint (expected format {FORMAT!r}, found {found!r})"
        )
    return data


def config_differences(saved, current, ignore=(), prefix: str = "") -> list[str]:
    """The dotted keys where two resolved configs (plain dicts) differ, as readable lines.

    Args:
        saved: the config stored in a checkpoint.
        current: the config of the run that wants to resume it.
        ignore: dotted keys (or prefixes of them, such as ``"eval"``) allowed to differ.
    """
    if prefix in ignore:
        return []
    if isinstance(saved, dict) and isinstance(current, dict):
        out = []
        for k in sorted(set(saved) | set(current), key=str):
            key = f"{prefix}.{k}" if prefix else str(k)
            if k not in saved:
                out += [] if key in ignore else [f"{key}: absent in the checkpoint, now {current[k]!r}"]
            elif k not in current:
                out += [] if key in ignore else [f"{key}: {saved[k]!r} in the checkpoint, now absent"]
            else:
                out += config_differences(saved[k], current[k], ignore, key)
        return out
    return [] if saved == current else [f"{prefix}: {saved!r} in the checkpoint, now {current!r}"]

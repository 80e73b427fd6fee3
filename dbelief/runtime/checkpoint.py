"""Atomic checkpoint files: written to a temporary file beside the target, then renamed, so a
crash mid-write never leaves a half-written checkpoint in place.

A checkpoint is a dict of tensors, numbers, strings, lists and dicts, loaded with
``torch.load(weights_only=True)``: a learner's ``state_dict()`` must be made of those (a replay
buffer as tensors, an optimizer's ``state_dict()``), never of pickled objects, so that opening a
foreign file cannot run code.
"""

from __future__ import annotations

from pathlib import Path

import torch

from dbelief._files import atomic_write

__all__ = [
    "save_checkpoint", "load_checkpoint", "config_differences", "check_config", "rng_state",
    "set_rng_state", "CheckpointError", "FORMAT", "atomic_write",
]

FORMAT = "dbelief-checkpoint-v1"


class CheckpointError(ValueError):
    """A checkpoint that is missing, truncated, foreign or incompatible."""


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


def check_config(path, ckpt: dict, config: dict, ignore=()) -> None:
    """Refuse to resume ``ckpt`` (loaded from ``path``) with a resolved ``config`` that differs
    from the one it was saved with, except at the dotted keys ``ignore``.

    Raises:
        CheckpointError: listing the keys that differ.
    """
    diff = config_differences(ckpt.get("config"), config, ignore=ignore)
    if diff:
        raise CheckpointError(
            f"{path} comes from a run with a different config, so it cannot be resumed with "
            "this one:\n  " + "\n  ".join(diff)
            + "\nresume with the overrides the run was started with (the 'Resume with:' line it "
            "logged when it stopped), or choose another output_dir"
        )


def rng_state() -> dict:
    """The global torch generators' states (CPU, and CUDA where initialized)."""
    cuda = torch.cuda.get_rng_state_all() if torch.cuda.is_initialized() else None
    return {"torch": torch.get_rng_state(), "cuda": cuda}


def set_rng_state(state: dict) -> None:
    """Restore what :func:`rng_state` returned."""
    torch.set_rng_state(state["torch"])
    if state["cuda"] is not None and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])

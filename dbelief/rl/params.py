"""Fitted belief parameters on disk: what ``python -m dbelief.fit`` writes and
``method.params=PATH`` (e.g. ``method=learned``) loads.

A params file holds the revision's ``state_dict`` (β as its logit, r, and for Jeffrey the
threshold and log-temperature), the knowledge matrices (model §4) and, if they were fitted, the
stacked transition tensors (model §3), tagged with :data:`FORMAT` and the model's attribute sizes.
Nothing here knows a domain: the attributes are the keys of the ``sizes`` that the caller gives
(:func:`dbelief.rl.builders.make_belief_transform` passes its model's).
"""

from __future__ import annotations

import itertools
from pathlib import Path

import torch
from torch import nn

from dbelief._files import atomic_write

__all__ = ["FORMAT", "ParamsError", "save_params", "load_params", "apply_revision_params", "target_of"]

FORMAT = "dbelief-params-v1"


class ParamsError(ValueError):
    """A params file that is missing, unreadable, not a params file, or does not fit."""


def target_of(module: nn.Module) -> str:
    """The ``_target_`` path of a module's class, e.g. ``dbelief.core.revision.Normalization``."""
    return f"{type(module).__module__}.{type(module).__qualname__}"


def save_params(path, *, method: str, revision: nn.Module, knowledge, sizes: dict[str, int],
                transitions: torch.Tensor | None = None, info: dict | None = None) -> None:
    """Write a params file atomically (a crash never leaves half a file in place)."""
    payload = {
        "format": FORMAT,
        "method": method,
        "revision_target": target_of(revision),
        "revision": {k: v.detach().cpu().clone() for k, v in revision.state_dict().items()},
        "knowledge": {f"{o}|{g}": P.detach().cpu().double().clone()
                      for (g, o), P in knowledge.conditionals().items()},
        "transitions": None if transitions is None else transitions.detach().cpu().double().clone(),
        "sizes": dict(sizes),
        "info": info or {},
    }
    atomic_write(Path(path), lambda f: torch.save(payload, f))


def load_params(path, sizes: dict[str, int], transitions_shape: tuple[int, ...] | None = None) -> dict:
    """Load and check a params file against the attribute ``sizes`` (``{attribute: number of
    values}``, in the model's attribute order: its keys are the attributes whose knowledge
    matrices the file must hold).

    Returns the payload with ``knowledge`` as ``{(given, of): matrix}``.

    Raises:
        ParamsError: naming the file and the problem: missing, unreadable, not a params file,
            fitted on a map with other sizes, or a matrix of the wrong shape.
    """
    path = Path(path)
    if not path.is_file():
        raise ParamsError(f"method.params: no params file at {path}")
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # torch raises several types for damaged or foreign files
        raise ParamsError(f"method.params: {path} is not a readable params file: {e}") from None
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise ParamsError(f"method.params: {path} is not a dbelief params file (expected format {FORMAT!r})")
    got = {k: int(v) for k, v in dict(data.get("sizes", {})).items()}
    if got != dict(sizes):
        raise ParamsError(
            f"method.params: {path} was fitted on a map with attribute sizes {got}, "
            f"this map has {dict(sizes)}"
        )
    knowledge = {}
    for g, o in itertools.permutations(sizes, 2):
        P = data.get("knowledge", {}).get(f"{o}|{g}")
        if not isinstance(P, torch.Tensor) or tuple(P.shape) != (sizes[g], sizes[o]):
            shape = None if not isinstance(P, torch.Tensor) else tuple(P.shape)
            raise ParamsError(
                f"method.params: {path}: knowledge P({o} | {g}) has shape {shape}, the map needs "
                f"{(sizes[g], sizes[o])}"
            )
        knowledge[(g, o)] = P
    data["knowledge"] = knowledge
    T = data.get("transitions")
    if T is not None and transitions_shape is not None and tuple(T.shape) != tuple(transitions_shape):
        raise ParamsError(
            f"method.params: {path}: transitions have shape {tuple(T.shape)}, the map needs "
            f"{tuple(transitions_shape)}"
        )
    if not isinstance(data.get("revision"), dict):
        raise ParamsError(f"method.params: {path} has no revision parameters")
    return data


def apply_revision_params(revision: nn.Module, data: dict, path) -> None:
    """Load the revision's fitted values into ``revision`` (same class required)."""
    want = data.get("revision_target")
    if want != target_of(revision):
        raise ParamsError(
            f"method.params: {path} was fitted for {want}, but this method's revision is "
            f"{target_of(revision)}"
        )
    own = revision.state_dict()
    state = data["revision"]
    if set(state) != set(own) or any(tuple(state[k].shape) != tuple(own[k].shape) for k in own):
        raise ParamsError(
            f"method.params: {path}: revision entries {sorted(state)} do not fit {sorted(own)}"
        )
    # Through load_state_dict, so that a fixed operator re-reads its values (its fast path).
    revision.load_state_dict({k: state[k].to(v) for k, v in own.items()})

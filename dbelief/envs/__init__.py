"""Environments: the fetch map and its MDP (model §1-4), the batched TorchRL fetch env, the
gymnasium wrapper and planning on the map. Lazy, so that ``dbelief.envs.grid`` costs torch
alone."""

from __future__ import annotations

import importlib

_EXPORTS = {
    "FetchEnv": "dbelief.envs.fetch",
    "FetchMap": "dbelief.envs.grid",
    "fetch_map": "dbelief.envs.grid",
    "FetchMDP": "dbelief.envs.mdp",
    "ACTIONS": "dbelief.envs.grid",
    "ATTRIBUTES": "dbelief.envs.grid",
    "HEADINGS": "dbelief.envs.grid",
}
__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'dbelief.envs' has no attribute {name!r}")


def __dir__():
    return __all__

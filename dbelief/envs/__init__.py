"""Environments: the fetch map and its MDP (model §1-4), the batched TorchRL fetch env, the
gymnasium wrapper and planning on the map. Lazy, so that ``dbelief.envs.grid`` costs torch
alone."""

from __future__ import annotations

from dbelief._lazy import lazy_exports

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


__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS, globals())

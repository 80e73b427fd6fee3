"""The object fetching task (docs/model.md §1-4): its map, MDP table and model, the batched
TorchRL env, planning on the map and the numpy reference loop. Lazy, so that
``dbelief.domains.fetch.grid`` costs torch alone."""

from __future__ import annotations

from dbelief._lazy import lazy_exports

_EXPORTS = {
    "FetchEnv": "dbelief.domains.fetch.env",
    "GeneratedFetchEnv": "dbelief.domains.fetch.env",
    "generate_map": "dbelief.domains.fetch.grid",
    "FetchMap": "dbelief.domains.fetch.grid",
    "fetch_map": "dbelief.domains.fetch.grid",
    "FetchMDP": "dbelief.domains.fetch.mdp",
    "fetch_model": "dbelief.domains.fetch.grid",
    "ACTIONS": "dbelief.domains.fetch.grid",
    "ATTRIBUTES": "dbelief.domains.fetch.grid",
    "HEADINGS": "dbelief.domains.fetch.grid",
}
__all__ = sorted(_EXPORTS)


__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS, globals())

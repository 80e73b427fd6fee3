"""RockSample(n, k) (docs/model.md, "RockSample"): its rules and instances, its correlated-rock
prior, its model and its batched TorchRL env. Lazy, so that ``dbelief.domains.rocksample.rules``
costs torch alone."""

from __future__ import annotations

from dbelief._lazy import lazy_exports

_EXPORTS = {
    "RockSample": "dbelief.domains.rocksample.rules",
    "rocksample": "dbelief.domains.rocksample.rules",
    "INSTANCES": "dbelief.domains.rocksample.rules",
    "default_groups": "dbelief.domains.rocksample.rules",
    "RockSampleEnv": "dbelief.domains.rocksample.env",
}
__all__ = sorted(_EXPORTS)


__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS, globals())

"""Domains: each builds a :class:`~dbelief.core.model.FactoredPOMDP` from its config (docs/model.md,
"The model"), and may add a faster env step of its own. :mod:`dbelief.domains.model_env` runs
any model as a batched TorchRL env."""

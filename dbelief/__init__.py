"""dbelief: POMDP belief estimation with domain knowledge, in PyTorch.

Revises a factored belief with domain knowledge through a bias belief, power-mean
normalization and Jeffrey's rule (T. Nguyen and J. Takeuchi, "Utilization of domain knowledge to
improve POMDP belief estimation"; see ``docs/model.md``). The model of a discrete factored POMDP
(:class:`FactoredPOMDP`), the operators and the filters are plain torch objects on ``(..., M)``
belief tensors in :mod:`dbelief.core`, which imports torch alone; domains (the fetch task, a
user's own model) build a model and run as batched TorchRL envs, and :class:`BeliefTransform`
joins the two.

The package is lazy: ``import dbelief`` loads nothing heavy, and each name below imports its
module on first use, so ``dbelief.JeffreyNormalization`` costs a torch import and no more.
"""

from __future__ import annotations

from dbelief._lazy import lazy_exports

_EXPORTS = {
    # torch-only core
    "Normalization": "dbelief.core.revision",
    "JeffreyRevision": "dbelief.core.revision",
    "JeffreyNormalization": "dbelief.core.revision",
    "NoRevision": "dbelief.core.revision",
    "jeffrey": "dbelief.core.revision",
    "jeffrey_relaxed": "dbelief.core.revision",
    "normalize": "dbelief.core.revision",
    "power_mean": "dbelief.core.revision",
    "Knowledge": "dbelief.core.knowledge",
    "bias_belief": "dbelief.core.knowledge",
    "knowledge_from_counts": "dbelief.core.knowledge",
    "BayesFilter": "dbelief.core.factored",
    "FactoredFilter": "dbelief.core.factored",
    "ExactFilter": "dbelief.core.exact",
    "ProjectedFilter": "dbelief.core.projected",
    "FactoredPOMDP": "dbelief.core.model",
    "ModelError": "dbelief.core.model",
    "value_iteration": "dbelief.core.planning",
    "BeliefFilter": "dbelief.core.filter",
    "FactoredBeliefFilter": "dbelief.core.filter",
    "BeliefUpdate": "dbelief.core.update",
    # domains
    "FetchMap": "dbelief.domains.fetch.grid",
    "fetch_model": "dbelief.domains.fetch.grid",
    "GridProjectedFilter": "dbelief.domains.fetch.projected",
    "fetch_map": "dbelief.domains.fetch.grid",
    "FetchMDP": "dbelief.domains.fetch.mdp",
    # TorchRL side
    "FetchEnv": "dbelief.domains.fetch.env",
    "ModelEnv": "dbelief.domains.model_env",
    "BeliefTransform": "dbelief.rl.transforms",
    "ExactBeliefTransform": "dbelief.rl.exact_transform",
    "FilterModule": "dbelief.rl.modules",
    "RevisionModule": "dbelief.rl.modules",
    "make_env": "dbelief.rl.builders",
    "make_learner": "dbelief.rl.builders",
    "Rollout": "dbelief.rl.rollout",
}
__all__ = sorted(_EXPORTS)


__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS, globals())

from dbelief import _gym_registration

_gym_registration.install()

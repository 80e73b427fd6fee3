"""dbelief: POMDP belief estimation with domain knowledge (Nguyen & Takeuchi), in PyTorch.

The operators are plain ``nn.Module``s on ``(..., M)`` belief tensors; the fetch task is a
batched TorchRL env, and :class:`BeliefTransform` joins the two.
"""

from dbelief.builders import make_env
from dbelief.envs import FetchEnv, FetchMap
from dbelief.exact import ExactBeliefTransform, ExactFilter
from dbelief.filter import BayesFilter, FactoredFilter
from dbelief.knowledge import Knowledge, bias_belief, knowledge_from_counts
from dbelief.modules import FilterModule, RevisionModule
from dbelief.revision import (
    JeffreyNormalization,
    JeffreyRevision,
    NoRevision,
    Normalization,
    jeffrey,
    jeffrey_relaxed,
    normalize,
    power_mean,
)
from dbelief.transforms import BeliefTransform

__all__ = [
    "BayesFilter",
    "BeliefTransform",
    "ExactBeliefTransform",
    "ExactFilter",
    "FactoredFilter",
    "FetchEnv",
    "FetchMap",
    "FilterModule",
    "JeffreyNormalization",
    "JeffreyRevision",
    "Knowledge",
    "NoRevision",
    "Normalization",
    "RevisionModule",
    "bias_belief",
    "jeffrey",
    "jeffrey_relaxed",
    "knowledge_from_counts",
    "make_env",
    "normalize",
    "power_mean",
]

from dbelief.envs.gym import register as _register_gym

_register_gym()

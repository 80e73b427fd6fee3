"""``TensorDictModule`` wrappers that give the operators keys : a plain operator on
tensors becomes pluggable into a tensordict pipeline, and the wrapped ``.module`` still takes
plain tensors.

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from dbelief.core.revision import Normalization
    >>> m = RevisionModule(Normalization(0.5, 1.0), in_keys=["belief_x", "bias_x"], out_keys=["belief_x"])
    >>> td = TensorDict({"belief_x": torch.tensor([[1.0, 0.0]]), "bias_x": torch.tensor([[0.5, 0.5]])}, [1])
    >>> m(td)["belief_x"]
    tensor([[0.7500, 0.2500]])
"""

from __future__ import annotations

from collections.abc import Sequence

from tensordict.nn import TensorDictModule
from torch import nn

__all__ = ["RevisionModule", "FilterModule"]


class RevisionModule(TensorDictModule):
    """A revision (``revision(belief, bias)``, model §5) reading and writing tensordict keys.

    Args:
        revision: e.g. :class:`~dbelief.core.revision.JeffreyNormalization`.
        in_keys: the belief's key and the bias's key, in that order.
        out_keys: where the revised belief goes (may be the belief's key).
    """

    def __init__(self, revision: nn.Module, in_keys: Sequence = ("belief", "bias"),
                 out_keys: Sequence = ("belief",)):
        if len(in_keys) != 2 or len(out_keys) != 1:
            raise ValueError(f"RevisionModule needs 2 in_keys and 1 out_key, got {list(in_keys)}, {list(out_keys)}")
        super().__init__(revision, in_keys=list(in_keys), out_keys=list(out_keys))


class FilterModule(TensorDictModule):
    """One filter step (paper Eq. 1, model §3) of a :class:`~dbelief.core.factored.BayesFilter` (or
    :class:`~dbelief.core.exact.ExactFilter`) reading and writing tensordict keys.

    Args:
        filter: called as ``filter(belief, obs, action, context)``.
        in_keys: the keys of those four inputs, in that order.
        out_keys: where the updated belief goes.
    """

    def __init__(self, filter: nn.Module,
                 in_keys: Sequence = ("belief", "obs", "action", "context"),
                 out_keys: Sequence = ("belief",)):
        if len(in_keys) != 4 or len(out_keys) != 1:
            raise ValueError(f"FilterModule needs 4 in_keys and 1 out_key, got {list(in_keys)}, {list(out_keys)}")
        super().__init__(filter, in_keys=list(in_keys), out_keys=list(out_keys))

"""A revision method of your own: a small ``nn.Module`` used through ``method.revision._target_``.

A revision takes the filtered belief ``b`` and the bias belief ``b*`` (paper Eq. 6), both
``(..., M)``, and returns the revised belief ``(..., M)`` (model §5-6). :class:`Sharpen` blends the
two in log space and sharpens the result, ``b' ∝ (b^(1-w) · b*^w)^k``: ``w = 0, k = 1`` is no
revision at all, ``w = 0.5`` a geometric mean like the power mean at ``r -> 0``.

Train with it (from the repository root; ``PYTHONPATH=examples`` makes ``sharpen`` importable)::

    PYTHONPATH=examples python -m dbelief.train method=normal method.name=sharpen \\
        method.revision._target_=sharpen.Sharpen +method.revision.weight=0.3 \\
        +method.revision.power=1.5 learner=qmdp

or draw it next to the paper's method: ``PYTHONPATH=examples python -m dbelief.render ...``
with the same overrides (see docs/extending.md).
"""

from __future__ import annotations

import torch
from torch import nn


class Sharpen(nn.Module):
    """``b' ∝ (b^(1-w) · b*^w)^k`` over the last dim.

    Args:
        weight: ``w`` in [0, 1], the bias belief's share.
        power: ``k > 0``; above 1 sharpens, below 1 flattens.
    """

    # Zeros stay zero and each row is normalized on its own, so a zero-padded stack of the
    # attributes' beliefs (x, y: 13 values, l: 4 padded to 13) is revised correctly at once.
    padding_safe = True

    def __init__(self, weight: float = 0.3, power: float = 1.5):
        super().__init__()
        if not 0.0 <= float(weight) <= 1.0:
            raise ValueError(f"weight must be in [0, 1], got {weight!r}")
        if not float(power) > 0.0:
            raise ValueError(f"power must be > 0, got {power!r}")
        self.weight, self.power = float(weight), float(power)

    def forward(self, belief: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
        tiny = torch.finfo(belief.dtype).tiny
        log = (1.0 - self.weight) * belief.clamp_min(tiny).log() + self.weight * bias.clamp_min(tiny).log()
        out = torch.where(belief > 0, (self.power * log).exp(), torch.zeros_like(belief))
        total = out.sum(-1, keepdim=True)
        # A row the bias rules out entirely keeps the filtered belief rather than dividing by 0.
        return torch.where(total > 0, out / total.clamp_min(tiny), belief)

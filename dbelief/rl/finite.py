"""The guard against non-finite numbers in training: a NaN or an inf in a loss, a gradient or a
belief stops the run at once, with one line that names the part, instead of training on and
writing the poisoned state into the next checkpoint.

Gradients through the belief recursion can blow up (``learner.train_belief``: the TD loss
through the projected filter's ``K`` and the revision's β, r), and a diverging network gives
inf Q-values; either way every later number is garbage. Each check is one host read of a
scalar (``torch.isfinite(...).all()``); a learner checks its loss and gradient norm once per
update, the loop the beliefs once per env step.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence

import torch
from torch import nn

__all__ = ["NonFiniteError", "all_finite", "check_finite", "checked_step"]


class NonFiniteError(ValueError):
    """A NaN or an inf where training needs finite numbers. Its message names the part (``the
    DQN loss``, ``the gradient``, ``belief_x``); the training loop adds the step and where the
    last good checkpoint is. A ``ValueError``, so every command reports it in one line."""


def all_finite(tensors: Iterable[torch.Tensor]) -> bool:
    """Whether every entry of every tensor is finite (one host read for all of them)."""
    flags = [torch.isfinite(t).all() for t in tensors]
    return bool(torch.stack(flags).all()) if flags else True


def check_finite(part: str, *tensors: torch.Tensor) -> None:
    """Raise :class:`NonFiniteError` naming ``part`` unless every entry of ``tensors`` is finite.

    Examples:
        >>> check_finite("the loss", torch.tensor(1.0))
        >>> check_finite("the loss", torch.tensor(float("nan")))
        Traceback (most recent call last):
        ...
        dbelief.rl.finite.NonFiniteError: the loss is not finite (nan)
    """
    if all_finite(tensors):
        return
    bad = next(t for t in tensors if not bool(torch.isfinite(t).all()))
    value = bad[~torch.isfinite(bad)].flatten()[0].item() if bad.ndim else bad.item()
    raise NonFiniteError(f"{part} is not finite ({value})")


def checked_step(optim: torch.optim.Optimizer, loss: torch.Tensor, params: Sequence[torch.Tensor],
                 grad_clip: float | None, name: str, update: int) -> None:
    """One gradient step of a learner: ``loss.backward()``, the gradient norm clipped to
    ``grad_clip`` (or only measured, ``None``), then ``optim.step()`` — unless the loss or the
    norm is not finite: then :class:`NonFiniteError` (``the <name> loss at update <update>``, or
    ``the gradient at ...``) before the step, so the parameters are still the last good ones.
    One host read for both checks."""
    optim.zero_grad(set_to_none=True)
    loss.backward()
    if grad_clip is not None:
        norm = nn.utils.clip_grad_norm_(params, grad_clip, foreach=True)
    else:
        norm = nn.utils.get_total_norm([p.grad for p in params if p.grad is not None], foreach=True)
    if not all_finite([loss.detach(), norm]):
        check_finite(f"the {name} loss at update {update}", loss.detach())
        check_finite(f"the gradient at update {update}", norm)
    optim.step()

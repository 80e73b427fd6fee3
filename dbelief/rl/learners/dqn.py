"""DQN on the continuous belief, assembled from TorchRL's parts.

The paper's learner quantizes the belief to 0.1 so that a table can hold it (model §7); a
Q-network reads it as it is. Input: the beliefs ``belief_<attribute>`` (model §3, after the
method's revision, model §6) as the transformed env writes them, and the features of the
context (the model's ``context_features[context]``; fetch: the heading one-hot and the
holding flag). Parts: an ``MLP`` in a ``QValueActor``, ``DQNLoss`` (double DQN as an option) with
a TD(0) target, ``SoftUpdate`` or ``HardUpdate`` of the target network, a
``TensorDictReplayBuffer`` on ``LazyTensorStorage`` and an annealed ``EGreedyModule``
(:class:`~dbelief.rl.learners.base.SeededEGreedy`: TorchRL's, on the learner's generator).

Exploration: the reward is sparse and a collision ends the episode, so ε-greedy alone
rarely reaches the object. Two remedies are config: ``env.start=any`` for training (the loop
always evaluates from the hall), and ``demo_episodes``: the first training episodes are played
by the QMDP planner (:class:`~dbelief.rl.learners.qmdp.QMDPPlanner`) on the same beliefs, so the
replay buffer starts with successful trajectories. As in DQfD (Hester et al. 2018) the
demonstrations are kept for the whole run in a buffer of their own, a share of every batch
(at least ``demo_ratio``) comes from it, and a large-margin loss (their Eq. 2) on those
transitions makes the greedy action match the demonstrator's where ``demo_margin > 0`` (or,
with ``demo_margin_over="best"``, one of the actions tied at the demonstrator's best).
"""

from __future__ import annotations

import math
import zlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import torch
from tensordict import NestedKey, TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictModuleBase, TensorDictSequential
from torch import nn
from torchrl.data import Categorical, LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs.transforms import MultiStepTransform
from torchrl.modules import MLP, QValueActor, QValueModule
from torchrl.objectives import DQNLoss, HardUpdate, LossModule, SoftUpdate, ValueEstimators

from dbelief.rl.learners.base import (ReplayLearner, SeededEGreedy, check_positive, demo_rows, exploring,
                                    tied_best)
from dbelief.rl.belief_windows import CARRY_KEY, WINDOW_KEY, trained_belief
from dbelief.rl.finite import checked_step
from dbelief.rl.learners.qmdp import TIE_BREAKS, QMDPPlanner
from dbelief.rl.learners.self_loop import SelfLoopBackup
from dbelief.rl.replay import buffer_state, load_buffer_state, pack, unpack
from dbelief.rl.transforms import CONTEXT_KEY, belief_key

__all__ = ["BeliefQNet", "DEMO_BEST_KEY", "DemonstrationMixer", "DemonstrationMarginLoss", "DQNLearner",
           "check_demo_options", "with_demo_best"]

#: Where the :class:`DemonstrationMixer` writes the demonstrator's best actions, ``(B, A)`` bool.
DEMO_BEST_KEY = "demo_best"
#: The least belief that :class:`BeliefQNet`'s log features tell apart from 0.
LOG_FLOOR = 1e-6
#: Where ``learner.n_step > 1`` stores how many steps a transition spans (``DQNLoss``'s value
#: estimator discounts its bootstrap by ``gamma ** steps_to_next_obs``).
STEPS_KEY = "steps_to_next_obs"


class BeliefQNet(nn.Module):
    """``Q(b, c, ·)``: an MLP on the beliefs followed by the context's features
    ``[b_1, ..., b_k, context_features[c]]`` (fetch: ``[b_x, b_y, b_l, onehot(d), h]``).

    With ``outer=True`` the first two beliefs enter as their outer product
    ``b_x(x) · b_y(y)`` (the cell belief under the factored filter's independence, as QMDP
    reads it) instead of side by side: a value that depends on the cell is then linear in the
    input, where a plain MLP has to learn the product itself.

    With ``log_input=True`` every belief entry also enters as ``log(max(b, 1e-6)) / log(1e6)``,
    in ``[-1, 0]``: a value known to be absent (``b = 1e-4``) is then far from one that is
    merely unlikely (``b = 0.05``), where in ``b`` itself the two differ by 0.05. A RockSample
    Check of a rock already known bad is worth ``γ`` times the best action, and Checks of
    uncertain rocks are worth more, so a Q-network has to tell those beliefs apart
    (docs/results_rocksample.md, "The loop that is left").

    Args:
        sizes: number of values of each belief attribute, e.g. ``{"x": 13, "y": 13, "l": 4}``.
        n_actions: number of Q-values out.
        hidden: widths of the hidden layers (each >= 1).
        outer: the outer-product input above.
        log_input: the log features above, beside the beliefs (and beside their outer product).
        context_features: ``(C, F)``, how the network sees each context (a model's
            ``context_features``); ``None``: the network reads the beliefs alone.

    Shapes: each belief ``(B, M_i)``, then (with ``context_features``) the context ``(B,)``
    int → ``(B, A)``.
    """

    def __init__(self, sizes: Mapping[str, int], n_actions: int, hidden: Sequence[int],
                 outer: bool = False, context_features: torch.Tensor | None = None,
                 log_input: bool = False):
        super().__init__()
        m = list(sizes.values())
        if outer and len(m) < 2:
            raise ValueError(f"outer=True needs two belief attributes, got sizes {dict(sizes)}")
        self.outer, self.log_input = bool(outer), bool(log_input)
        n_beliefs = m[0] * m[1] + sum(m[2:]) if outer else sum(m)
        n_beliefs *= 2 if self.log_input else 1
        # A plain tensor, not a buffer: the loss module's parameters (and the target network's)
        # are the MLP's alone. The features are exact in any float dtype (fetch's are 0 / 1).
        self.context_features = (None if context_features is None
                                 else torch.as_tensor(context_features, dtype=torch.float32))
        if self.context_features is not None and self.context_features.ndim != 2:
            raise ValueError(f"context_features must be (C, F), got {tuple(self.context_features.shape)}")
        n_context = 0 if self.context_features is None else self.context_features.shape[1]
        self.n_in = n_beliefs + n_context
        self.mlp = MLP(in_features=self.n_in, out_features=n_actions, num_cells=list(hidden),
                       activation_class=nn.ReLU)

    def forward(self, *inputs: torch.Tensor) -> torch.Tensor:
        return self.mlp(self.features(*inputs))

    def features(self, *inputs: torch.Tensor) -> torch.Tensor:
        """The MLP's input ``(B, n_in)`` from the beliefs and (with ``context_features``) the
        context."""
        if self.context_features is None:
            beliefs, context = list(inputs), None
        else:
            *beliefs, context = inputs
        dtype = beliefs[0].dtype
        if self.outer:
            bx, by, *rest = beliefs
            beliefs = [(bx.unsqueeze(-1) * by.unsqueeze(-2)).flatten(-2), *rest]
        if self.log_input:
            beliefs = [*beliefs, *(b.clamp_min(LOG_FLOOR).log() / -math.log(LOG_FLOOR) for b in beliefs)]
        if context is not None:
            table = self.context_features.to(device=context.device, dtype=dtype)
            beliefs = [*beliefs, table[context.long()]]
        return torch.cat(beliefs, dim=-1)


class DemonstrationMixer(TensorDictModuleBase):
    """The demonstrations inside the DQN policy (DQfD, Hester et al. 2018): while exploring,
    the envs that play a demonstration take the demonstrator's action instead of the
    learner's.

    The first ``episodes`` training episodes are demonstrations: at the first call on a batch
    of ``B`` envs the first ``min(B, episodes)`` envs start one, and :meth:`advance` hands the
    next ones, in env order, to the envs whose episode ended, while any are left.

    It also writes the actions the margin loss (:class:`DemonstrationMarginLoss`) takes as
    demonstrated, :data:`DEMO_BEST_KEY`: the shown action alone (``ties=False``, DQfD), or
    with ``ties=True`` every action tied at the maximum of the demonstrator's
    ``"action_value"`` (the QMDP planner's RockSample Checks all tie, docs/design.md, "Ties
    are broken at random"; the shown action alone where the demonstrator writes no values);
    all false for the envs not playing one.

    Args:
        demonstrator: the demonstrator's policy module (it writes ``"action"``, and may write
            ``"action_value"`` ``(B, A)``); run on a selection of the tensordict, so that it
            leaves the learner's entries alone.
        episodes: how many demonstration episodes to play.
        n_actions: ``A``, the size of the action space.
        ties: mark the demonstrator's tied best actions, not only the one it drew.
        device: device of the mask.

    Reads the demonstrator's ``in_keys`` and ``"action"``; writes ``"action"`` and
    :data:`DEMO_BEST_KEY` ``(B, A)`` bool.
    """

    out_keys = ["action", DEMO_BEST_KEY]

    def __init__(self, demonstrator: TensorDictModuleBase, episodes: int, n_actions: int,
                 ties: bool = False, device=None):
        super().__init__()
        self.demonstrator = demonstrator
        self.in_keys = [*demonstrator.in_keys, "action"]
        self.n_actions, self.ties = int(n_actions), bool(ties)
        self.episodes, self.device = int(episodes), torch.device(device or "cpu")
        self.started = 0  # demonstration episodes handed out so far
        self.mask: torch.Tensor | None = None  # (B,) bool: which envs play a demonstration now

    def current(self, B: int) -> torch.Tensor:
        """The ``(B,)`` mask of the envs playing a demonstration (started on first use)."""
        if self.mask is None or self.mask.shape[0] != B:
            n = min(B, self.episodes - self.started)
            self.mask = torch.arange(B, device=self.device) < n
            self.started += n
        return self.mask

    def advance(self, done: torch.Tensor) -> None:
        """Envs whose episode ended (``done`` ``(B,)``) take the next demonstrations."""
        left = self.episodes - self.started
        rank = done.long().cumsum(0) - 1
        new = done & (rank < left)
        self.mask = torch.where(done, new, self.current(done.shape[0]))
        self.started += int(new.sum())

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if not exploring():
            return tensordict
        action = tensordict.get("action")
        demo = self.current(action.shape[0])
        best = torch.zeros(*action.shape, self.n_actions, dtype=torch.bool, device=action.device)
        if bool(demo.any()):
            out = self.demonstrator(tensordict.select(*self.demonstrator.in_keys))
            shown = out.get("action")
            tensordict.set("action", torch.where(demo, shown, action))
            q = out.get("action_value", None) if self.ties else None
            rated = (tied_best(q) if q is not None else
                     torch.nn.functional.one_hot(shown.long(), self.n_actions).bool())
            best = rated & demo.unsqueeze(-1)
        tensordict.set(DEMO_BEST_KEY, best)
        return tensordict


class DemonstrationMarginLoss(LossModule):
    """DQfD's large-margin loss ``J_E`` (Hester et al. 2018, Eq. 2) on the demonstrated
    transitions of a batch of ``N``:

    ``weight · Σ_{demo} (max_a [Q(s, a) + l · (a ∉ E)] − max_{a ∈ E} Q(s, a)) / N``

    where ``E`` is the set of actions the demonstrator rated best (:data:`DEMO_BEST_KEY`), so
    that the greedy action is one of them, by a margin ``l`` over the rest; 0 where the batch
    holds no demonstration. Q is the value network's output on those transitions only. Where
    ``E`` is the shown action ``a_E`` alone this is DQfD's ``max_a [Q(s, a) + l · (a ≠ a_E)] −
    Q(s, a_E)``, bit for bit. Where the demonstrator's best actions tie (QMDP's Checks on
    RockSample, one drawn at random each step), DQfD's form would ask each drawn Check to beat
    the others by ``l`` at nearly the same belief; with the set, the margin says "a Check" and
    the TD loss chooses which.

    Args:
        value_network: writes ``Q(s, ·)`` ``(N, A)`` under the ``action_value`` key (the
            actor's first module, the network's ``TensorDictModule``, so its parameters are the
            DQN loss's; with ``learner.self_loop_target`` too, the raw values).
        margin: ``l`` (> 0).
        weight: the factor next to the TD loss.

    Keys (``set_keys``): ``demo_best`` (``E``, bool ``(N, A)``), ``demo`` (bool ``(N,)``:
    which transitions were demonstrated), ``action_value``. Writes ``"loss_margin"``.
    """

    @dataclass
    class _AcceptedKeys:
        """The tensordict keys read (configurable with ``set_keys``)."""

        demo_best: NestedKey = "demo_best"
        demo: NestedKey = "demo"
        action_value: NestedKey = "action_value"

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys
    out_keys = ["loss_margin"]

    def __init__(self, value_network: TensorDictModule, *, margin: float, weight: float = 1.0):
        super().__init__()
        self.q_network = value_network
        self.margin, self.weight = float(margin), float(weight)

    @property
    def in_keys(self) -> list:
        return [*self.q_network.in_keys, self.tensor_keys.demo_best, self.tensor_keys.demo]

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass  # a supervised loss: no value estimator

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        keys = self.tensor_keys
        demo = tensordict.get(keys.demo)
        if not bool(demo.any()):
            return TensorDict({"loss_margin": torch.zeros((), device=demo.device)})
        shown = tensordict.select(*self.q_network.in_keys, keys.demo_best)[demo]
        q = self.q_network(shown).get(keys.action_value)
        j_e = large_margin(q, shown.get(keys.demo_best), self.margin)
        return TensorDict({"loss_margin": self.weight * (j_e.sum() / demo.numel())})


def large_margin(q: torch.Tensor, best: torch.Tensor, margin: float) -> torch.Tensor:
    """``max_a [Q(s, a) + l · (a ∉ E)] − max_{a ∈ E} Q(s, a)`` per transition
    (:class:`DemonstrationMarginLoss`; DQfD's Eq. 2, Hester et al. 2018, where ``E = {a_E}``):
    ``q`` ``(N, A)``, ``best`` ``E`` ``(N, A)`` bool, not empty in any row → ``(N,)``."""
    bonus = q.new_full(q.shape, margin).masked_fill(best, 0.0)
    return (q + bonus).max(-1).values - q.masked_fill(~best, float("-inf")).max(-1).values


class DQNLearner(ReplayLearner):
    """Deep Q-learning on the continuous belief, behind the loop's interface.

    :attr:`policy` is ``TensorDictSequential(QValueActor, SeededEGreedy)``, with
    :class:`~dbelief.rl.learners.self_loop.SelfLoopBackup` between the two where
    ``self_loop_backup``, followed by the :class:`DemonstrationMixer` where ``demo_episodes > 0``; the loss is ``DQNLoss`` plus, where
    ``demo_margin > 0``, the :class:`DemonstrationMarginLoss`.

    One update is TorchRL's: a batch from the replay buffers' ``sample`` (:meth:`_sample`),
    the loss of ``DQNLoss`` plus the margin loss (:meth:`loss_of`), an Adam step, then
    ``SoftUpdate.step()`` or ``HardUpdate.step()`` on the target network. Their settings are
    the update's: a ``DQNLoss`` made with other options computes another loss.

    Each loop step stores the ``B`` transitions in the replay buffer and, once it holds
    ``learning_starts`` of them, takes one gradient step per ``transitions_per_update`` new
    transitions, on batches of ``batch_size`` sampled uniformly. A terminated transition does not bootstrap, a truncated
    one does (as in model §7).

    Args:
        sizes, n_actions, total_episodes, seed, device: given by
            :func:`~dbelief.rl.builders.make_learner`.
        hidden: hidden-layer widths of the Q-network.
        outer_input: feed ``b_x ⊗ b_y`` instead of ``b_x, b_y`` (:class:`BeliefQNet`).
        log_input: feed each belief's log too, floored at 1e-6 and scaled into ``[-1, 0]``
            (:class:`BeliefQNet`).
        lr: Adam learning rate.
        gamma: discount of the TD target.
        batch_size, buffer_size: replay batch and capacity (transitions).
        learning_starts: transitions stored before the first update.
        transitions_per_update: one gradient step per this many stored transitions, so the
            replay ratio (``batch_size / transitions_per_update`` samples per transition) does
            not change with ``train.num_envs``.
        double_dqn: action of the target chosen by the online network (van Hasselt et al.).
        loss_function: ``"l2"``, ``"l1"`` or ``"smooth_l1"`` (Huber).
        target_update: ``"soft"`` (Polyak, ``tau`` per update) or ``"hard"`` (a copy every
            ``hard_update_interval`` updates).
        grad_clip: max gradient norm (``None``: no clipping).
        epsilon_start, epsilon_end, epsilon_fraction: ε annealed linearly by
            ``EGreedyModule`` over this fraction of the training episodes.
        demo_episodes: the first this many training episodes are played by the QMDP planner
            (needs ``model``); 0 turns demonstrations off.
        demo_rule: the planner's rule, ``"qmdp"``, ``"mls"`` or ``"true_state"`` (the fully
            observable optimal policy, to test whether the belief keeps the information)
            (:class:`~dbelief.rl.learners.qmdp.QMDPPlanner`).
        demo_ratio: the least share of each batch drawn from the demonstrations (DQfD keeps
            them, instead of letting the agent's own transitions overwrite them).
        demo_margin: DQfD's margin ``l`` of the supervised loss on demonstrated transitions,
            ``max_a [Q(s, a) + l · (a ≠ a_E)] − Q(s, a_E)``; 0 turns it off.
        demo_margin_over: ``"shown"``: the margin is over the action the demonstrator took
            (DQfD); ``"best"``: over the set of actions it rated best, tied at its maximum
            (:class:`DemonstrationMarginLoss`), so that a drawn tie is not taught as a
            preference.
        demo_tie_break: how the demonstrator chooses among its tied best actions,
            ``"random"`` or ``"information"`` (the planner's ``tie_break``; with it the
            margin belongs over the shown action).
        demo_loss_weight: weight of that loss next to the TD loss.
        model: the :class:`~dbelief.core.model.FactoredPOMDP` (``make_learner`` passes the
            env's): the belief sizes (where ``sizes`` is not given), the context's features
            the network reads (``model.context_features``) and the planner's model. ``None``:
            the network reads the beliefs alone, and there are no demonstrations.
        horizon, joint_key: the planner's (:class:`~dbelief.rl.learners.qmdp.QMDPPlanner`;
            ``make_learner`` passes the env's ``max_steps`` and the filter's joint key).
        demo_attributes: the planner's ``attributes`` (default: all the model's).
        train_belief: the TD loss also trains the env's belief: the projected filter's ``K``
            and the revision's β, r where they are learnable (``make_learner`` builds them so
            and passes ``belief``), back-propagated through ``belief_window`` steps of the
            recursion (:mod:`dbelief.rl.belief_windows`, docs/model.md §7d); they share the
            optimizer (and ``lr``) with the Q-network.
        belief_window: ``L``, the steps of the recursion before ``b_t`` that the gradient
            flows through (>= 1).
        belief: the env's :class:`~dbelief.rl.transforms.BeliefTransform` (with
            ``train_belief``).
        self_loop_backup: choose the greedy action on the values of :class:`SelfLoopBackup`
            (an action that leaves the context and the belief where they are is worth its
            expected reward plus γ times the belief's value; docs/model.md §7e), in training
            and evaluation (``True``), or only where the policy acts greedily (``"greedy"``:
            evaluation and ``train.select``'s validations, so training is that of ``False``).
            The network and its loss are unchanged.
        self_loop_tol: how far a marginal may move for an action to count as such a self-loop.
        self_loop_target: the TD loss reads the backed-up values too: a self-loop's
            prediction is its Bellman value (its gradient reaches the other actions' values)
            and the target's max never takes a self-loop's raw value.
        n_step: ``n``, the steps of reward in each TD target (docs/model.md §7f; Sutton 1988,
            as in Rainbow, Hessel et al. 2018): TorchRL's ``MultiStepTransform`` turns each
            env's last ``n`` steps into one stored transition
            ``(b_t, a_t, Σ_{i<k} γ^i r_{t+i}, b_{t+k}, terminated_{t+k-1})``, ``k = n`` or up to
            the episode's end, and ``DQNLoss`` bootstraps it with ``γ^k``. A transition is
            stored ``n`` steps after it happens. 1: TD(0), as before. Measured on
            RockSample(7, 8) (3 seeds, docs/results_rocksample.md): no gain, 19.22 (n = 3) and
            19.80 (n = 5) against TD(0)'s 19.96, each with the self-loop backup at evaluation.

    Examples:
        >>> from dbelief.domains.fetch import FetchMap
        >>> m = FetchMap(map=["1#2", "hhh"], areas="12h", hall="h", target=[0, 0], object=[0, 2])
        >>> learner = DQNLearner(model=m.model(), hidden=[32])
        >>> learner.net.n_in  # b_x (2) + b_y (3) + b_l (3) + heading one-hot (4) + holding (1)
        13
    """

    name = "dqn"

    def __init__(
        self,
        sizes: Mapping[str, int] | None = None,
        n_actions: int = 4,
        total_episodes: int = 1000,
        hidden: Sequence[int] = (128, 128),
        outer_input: bool = False,
        log_input: bool = False,
        lr: float = 1e-3,
        gamma: float = 0.99,
        batch_size: int = 256,
        buffer_size: int = 200_000,
        learning_starts: int = 2_000,
        transitions_per_update: int = 16,
        double_dqn: bool = True,
        loss_function: str = "smooth_l1",
        target_update: str = "soft",
        tau: float = 0.005,
        hard_update_interval: int = 1000,
        grad_clip: float | None = 10.0,
        epsilon_start: float = 1.0,
        epsilon_end: float = 0.05,
        epsilon_fraction: float = 0.5,
        demo_episodes: int = 0,
        demo_rule: str = "qmdp",
        demo_ratio: float = 0.25,
        demo_margin: float = 0.0,
        demo_margin_over: str = "shown",
        demo_tie_break: str = "random",
        demo_loss_weight: float = 1.0,
        seed: int = 0,
        device=None,
        model=None,
        horizon: int | None = None,
        joint_key: str | None = None,
        demo_attributes: Sequence[str] | None = None,
        train_belief: bool = False,
        belief_window: int = 2,
        belief=None,
        self_loop_backup: bool = False,
        self_loop_tol: float = 0.01,
        self_loop_target: bool = False,
        n_step: int = 1,
    ):
        hidden = list(hidden)
        self.hidden = hidden
        if not hidden:
            raise ValueError("hidden must list at least one layer width, got []")
        for i, w in enumerate(hidden):
            check_positive(f"hidden[{i}]", w, integer=True)
        check_positive("lr", lr)
        check_positive("batch_size", batch_size, integer=True)
        check_positive("buffer_size", buffer_size, integer=True)
        check_positive("transitions_per_update", transitions_per_update, integer=True)
        if buffer_size < batch_size:
            raise ValueError(f"buffer_size ({buffer_size}) must be >= batch_size ({batch_size})")
        if not (isinstance(learning_starts, int) and learning_starts >= 0):
            raise ValueError(f"learning_starts must be an integer >= 0, got {learning_starts!r}")
        if not 0 <= float(gamma) <= 1:
            raise ValueError(f"gamma must be in [0, 1], got {gamma!r}")
        if loss_function not in ("l2", "l1", "smooth_l1"):
            raise ValueError(f"loss_function must be l2, l1 or smooth_l1, got {loss_function!r}")
        if target_update not in ("soft", "hard"):
            raise ValueError(f"target_update must be 'soft' or 'hard', got {target_update!r}")
        if target_update == "soft" and not 0 < float(tau) <= 1:
            raise ValueError(f"tau must be in (0, 1], got {tau!r}")
        if target_update == "hard":
            check_positive("hard_update_interval", hard_update_interval, integer=True)
        if grad_clip is not None:
            check_positive("grad_clip", grad_clip)
        for name, v in (("epsilon_start", epsilon_start), ("epsilon_end", epsilon_end),
                        ("epsilon_fraction", epsilon_fraction)):
            if not 0.0 <= float(v) <= 1.0:
                raise ValueError(f"{name} must be in [0, 1], got {v!r}")
        if epsilon_end > epsilon_start:
            raise ValueError(f"epsilon_end ({epsilon_end}) must be <= epsilon_start ({epsilon_start})")
        if not (isinstance(demo_episodes, int) and demo_episodes >= 0):
            raise ValueError(f"demo_episodes must be an integer >= 0, got {demo_episodes!r}")
        if not 0.0 <= float(demo_ratio) <= 1.0:
            raise ValueError(f"demo_ratio must be in [0, 1], got {demo_ratio!r}")
        if float(demo_margin) < 0 or float(demo_loss_weight) < 0:
            raise ValueError(f"demo_margin and demo_loss_weight must be >= 0, got "
                             f"{demo_margin!r}, {demo_loss_weight!r}")
        check_demo_options(demo_margin_over, demo_tie_break)
        for name, flag in (("outer_input", outer_input), ("log_input", log_input),
                           ("self_loop_target", self_loop_target)):
            if not isinstance(flag, bool):   # `learner.log_input=maybe` arrives as a string
                raise ValueError(f"learner.{name} must be true or false, got {flag!r}")
        if not (isinstance(self_loop_backup, bool) or self_loop_backup == "greedy"):
            raise ValueError(f"learner.self_loop_backup must be true, false or greedy, got {self_loop_backup!r}")
        check_positive("n_step", n_step, integer=True)
        if n_step > 1 and train_belief:
            raise ValueError("learner.n_step > 1 cannot go with learner.train_belief=true: the belief "
                             "windows recompute a one-step transition")
        if demo_episodes and model is None:
            raise ValueError("demo_episodes > 0 needs the model for the QMDP planner")
        if self_loop_backup and model is None:
            raise ValueError("learner.self_loop_backup needs the model: it predicts the belief with it")
        if self_loop_target and self_loop_backup is not True:
            raise ValueError("learner.self_loop_target=true needs learner.self_loop_backup=true")
        if sizes is None:
            if model is None:
                raise ValueError("sizes or model is needed: the belief attributes and their sizes")
            sizes = model.sizes

        self.device = torch.device(device or "cpu")
        self.model = model
        self.attributes = tuple(sizes)
        self.n_actions = n_actions
        self.in_keys = [belief_key(a) for a in self.attributes] + ([CONTEXT_KEY] if model is not None else [])
        # The network's initial weights come from the learner's seed, whatever the global RNG.
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(int(seed))
            self.net = BeliefQNet(sizes, n_actions, hidden, outer=outer_input,
                                  context_features=None if model is None else model.context_features,
                                  log_input=log_input)
            self.net.to(self.device)
        # Unbatched spec: the actor and ε-greedy apply to any batch of envs.
        spec = Categorical(n_actions, device=self.device)
        # learner.self_loop_backup: the greedy action is chosen on the backed-up values; with
        # learner.self_loop_target the TD loss reads them too (its prediction and its target),
        # else the network's own (docs/model.md §7e).
        self.self_loop = (SelfLoopBackup(model, gamma, self_loop_tol, device=self.device,
                                         greedy_only=self_loop_backup == "greedy")
                          if self_loop_backup else None)
        if self_loop_target:
            # QValueActor's own two parts with the backup between them: the same parameter
            # names (the backup has none), so checkpoints load with and without it.
            self.actor = TensorDictSequential(
                TensorDictModule(self.net, in_keys=self.in_keys, out_keys=["action_value"]),
                self.self_loop, QValueModule(spec=spec, action_space="categorical"))
        else:
            self.actor = QValueActor(self.net, in_keys=self.in_keys, spec=spec,
                                     action_space="categorical")
        self.loss = DQNLoss(self.actor, loss_function=loss_function, delay_value=True,
                            double_dqn=bool(double_dqn), action_space="categorical")
        self.loss.make_value_estimator(ValueEstimators.TD0, gamma=float(gamma))
        self.target = (SoftUpdate(self.loss, tau=float(tau)) if target_update == "soft"
                       else HardUpdate(self.loss, value_network_update_interval=hard_update_interval))
        self.double_dqn, self.loss_function = bool(double_dqn), loss_function
        self._params = list(self.loss.parameters())  # the online network's, i.e. self.net's
        # learner.train_belief: the TD loss also trains the env's filter and revision, through
        # the belief recursion over each transition's window (dbelief.rl.belief_windows).
        self.train_belief = bool(train_belief)
        self.belief, self.windows, self.belief_params = None, None, []
        if self.train_belief:
            self.windows, self.belief_params = trained_belief(belief, belief_window)
            self.belief = belief
        # The fused kernel (CPU and CUDA): one pass over each parameter instead of a dozen
        # per-tensor ops; it rounds differently from the for-loop Adam in the last bit.
        fused = self.device.type in ("cpu", "cuda")
        self.optim = torch.optim.Adam(
            [{"params": self._params}] + ([{"params": self.belief_params}] if self.belief_params else []),
            lr=float(lr), fused=fused, foreach=not fused)
        self.grad_clip = grad_clip
        self.annealing = max(1, round(float(epsilon_fraction) * total_episodes))
        # The learner's one generator: ε-greedy's coins and random actions, and the replay
        # buffers' draws (which transitions make a batch).
        self.rng = torch.Generator(device=self.device).manual_seed(int(seed))
        self.egreedy = SeededEGreedy(spec, float(epsilon_start), float(epsilon_end),
                                     self.annealing, generator=self.rng)
        self.batch_size, self.buffer_size = int(batch_size), int(buffer_size)
        self.buffer = self._replay_buffer(self.buffer_size)
        # Demonstrations only ever arrive in the first demo_episodes episodes, so this one
        # never fills up past what they hold (at most demo_episodes * max_steps transitions).
        self.demo_buffer = self._replay_buffer(int(buffer_size)) if demo_episodes else None
        self.demo_ratio = float(demo_ratio)
        self.step_keys = [*self.in_keys, "action", "demo", *([DEMO_BEST_KEY] if demo_episodes else []),
                          *[("next", k) for k in (*self.in_keys, "reward", "done", "terminated")],
                          *([WINDOW_KEY, CARRY_KEY] if self.windows is not None else [])]
        # learner.n_step: done_keys=[] so that the transform carries the window's last
        # ("next", "done" / "terminated") with its last belief; by default it would keep step
        # t's, and a window that ends the episode would bootstrap from its terminal belief.
        self.n_step = int(n_step)
        self.multi_step = (MultiStepTransform(self.n_step, float(gamma), done_keys=[])
                           if self.n_step > 1 else None)
        self.stored_keys = [*self.step_keys, *([STEPS_KEY] if self.multi_step is not None else [])]
        self.learning_starts = max(int(learning_starts), int(batch_size))
        self.transitions_per_update = int(transitions_per_update)
        self._owed = 0  # transitions stored since the last gradient step
        self.planner = (QMDPPlanner(model, sizes, n_actions, seed=seed, device=self.device,
                                    rule=demo_rule, horizon=horizon, joint_key=joint_key,
                                    attributes=demo_attributes, tie_break=demo_tie_break)
                        if demo_episodes else None)
        self.mixer = (DemonstrationMixer(self.planner.policy, demo_episodes, n_actions,
                                         ties=demo_margin_over == "best", device=self.device)
                      if demo_episodes else None)
        self.demonstrates = self.mixer is not None  # the loop counts demonstrations apart
        self.margin_loss = (DemonstrationMarginLoss(self.actor[0], margin=float(demo_margin),
                                                    weight=float(demo_loss_weight))
                            if float(demo_margin) > 0 else None)
        self.episodes = 0
        self.last_loss = float("nan")
        self.keep_replay = True  # checkpoint.replay: the agent's transitions in state_dict()
        # The demonstrator breaks ties with the planner's own generator.
        self._policy = TensorDictSequential(
            self.actor, *([self.self_loop] if self_loop_backup and not self_loop_target else []), self.egreedy,
            *([self.mixer] if self.mixer is not None else []))

    def _replay_buffer(self, capacity: int) -> TensorDictReplayBuffer:
        # No batch size here: _sample() splits each batch between two buffers. Both draw
        # from the learner's generator, so a run's batches follow its seed alone.
        rb = TensorDictReplayBuffer(storage=LazyTensorStorage(capacity, device=self.device))
        rb.set_rng(self.rng)
        return rb

    # ------------------------------------------------------------------ acting
    @property
    def policy(self) -> TensorDictSequential:
        return self._policy

    # ------------------------------------------------------------------ learning
    def update(self, transition: TensorDictBase) -> None:
        B = transition.batch_size[0]
        demo = self._demo_mask(B)
        transition.set("demo", demo.clone())
        if self.windows is not None:
            self.windows.attach(transition)
        data = transition.select(*self.step_keys)
        if self.multi_step is not None:
            # Each env's transition of n steps ago, now that its n rewards are known (None
            # while fewer than n + 1 steps have been seen).
            data = self.multi_step.inv(data.unsqueeze(-1))
            data = None if data is None else data.squeeze(-1).select(*self.stored_keys)
        if data is not None:
            self._store(data, data.get("demo"))
        if self.mixer is not None:
            self.mixer.advance(transition.get(("next", "done")).reshape(B))
        self._learn(0 if data is None else data.batch_size[0])

    def _sample(self) -> TensorDictBase:
        """A batch of ``batch_size`` transitions, drawn uniformly with replacement by the
        replay buffers' ``sample``: from the demonstrations in proportion to their share of
        what is stored, but at least ``demo_ratio`` of it while there are any (DQfD keeps
        them, instead of letting the agent's own transitions overwrite them)."""
        n_demo = len(self.demo_buffer) if self.demo_buffer is not None else 0
        k = demo_rows(n_demo, len(self.buffer), self.demo_ratio, self.batch_size)
        if k == 0:
            return self.buffer.sample(self.batch_size)
        if k == self.batch_size:
            return self.demo_buffer.sample(k)
        return torch.cat([self.demo_buffer.sample(k), self.buffer.sample(self.batch_size - k)])

    def loss_of(self, batch: TensorDictBase) -> torch.Tensor:
        """The loss of one update on a :meth:`_sample` batch ``(N,)``: ``DQNLoss``'s (double)
        DQN TD(0) loss, ``mean(ℓ(Q(s, a), y))`` with
        ``y = r + γ (1 − terminated) Q_target(s', argmax_a Q(s', a))`` (online argmax with
        ``double_dqn``, else ``max_a Q_target(s', a)``; with ``n_step > 1``, ``r`` is the
        transition's discounted sum of ``k`` rewards and ``γ`` is ``γ^k``, docs/model.md §7f),
        plus, where ``demo_margin > 0``,
        the :class:`DemonstrationMarginLoss` on the batch's demonstrated rows. With
        ``train_belief`` the batch's beliefs are first recomputed from their windows
        (:meth:`~dbelief.rl.belief_windows.BeliefWindows.beliefs`), so the loss is a function
        of the filter's and the revision's parameters too."""
        if self.windows is not None:
            batch = self.windows.beliefs(batch)
        loss = self.loss(batch)["loss"]
        if self.margin_loss is not None:
            loss = loss + self.margin_loss(batch)["loss_margin"]
        return loss

    def _gradient_step(self, batch: TensorDictBase) -> None:
        loss = self.loss_of(batch)
        checked_step(self.optim, loss, self._params + self.belief_params, self.grad_clip, "DQN",
                     self.updates + 1)
        self.target.step()
        self.updates += 1
        self.last_loss = loss.detach()  # read in metrics(): no device sync per update

    def set_progress(self, episodes: int) -> None:
        # EGreedyModule anneals per call of step(); one call per completed training episode.
        steps = min(int(episodes), self.annealing) - min(self.episodes, self.annealing)
        if steps > 0:
            self.egreedy.step(steps)
        self.episodes = int(episodes)

    # ------------------------------------------------------------------ reporting, state
    @property
    def epsilon(self) -> float:
        return float(self.egreedy.eps)

    def metrics(self) -> dict[str, float]:
        return {
            "epsilon": round(self.epsilon, 4),
            "loss": round(float(self.last_loss), 5),
            "buffer": self.stored,
            "demo_episodes_played": self.demo_started,
        }

    def state_dict(self) -> dict:
        """Everything a resumed run needs to be the same run: the networks (online
        and target, in the loss module), the optimizer, ε, the replay buffers' transitions at
        their filled length and their writers' positions, the learner's and the planner's
        generators, the demonstration bookkeeping and the counters. Tensors and plain
        containers only (``torch.load(weights_only=True)``); like ``nn.Module.state_dict`` it
        shares the live tensors, so save it before training on.

        With :attr:`keep_replay` false (``checkpoint.replay=false``) the agent's transitions
        are left out (the demonstrations are kept: they are not played again): the checkpoint
        is small, and a run resumed from it refills its buffer before it learns again
        (``learning_starts``), so it is no longer the uninterrupted run."""
        mask = None if self.mixer is None or self.mixer.mask is None else self.mixer.mask
        return {
            "net_input": {"outer": self.net.outer, "log_input": self.net.log_input},
            "loss_module": self.loss.state_dict(),
            "optim": self.optim.state_dict(),
            "egreedy": self.egreedy.state_dict(),
            "target_counter": int(getattr(self.target, "counter", 0)),
            "rng": self.rng.get_state(),
            "buffer": buffer_state(self.buffer, keep=self.keep_replay),
            "demo_buffer": None if self.demo_buffer is None else buffer_state(self.demo_buffer),
            "demo_mask": None if mask is None else mask.cpu().clone(),
            "planner_rng": None if self.planner is None else self.planner.rng.get_state(),
            "owed": self._owed,
            "last_loss": float(self.last_loss),
            "episodes": self.episodes,
            "updates": self.updates,
            "demo_started": self.demo_started,
            "belief": None if self.belief is None else self.belief.update.state_dict(),
            "windows": None if self.windows is None else self.windows.state_dict(),
            "n_step": self.n_step,
            "n_step_window": self._n_step_window(),
        }

    def _n_step_window(self) -> dict | None:
        """The steps ``learner.n_step``'s ``MultiStepTransform`` holds and has not stored yet
        (its private ``_buffer``, ``(B, n)``, as of TorchRL 0.15; TorchRL does not checkpoint
        it, and tests/test_dqn_nstep.py's resume tests fail if it moves), so that a resumed
        run stores the same transitions; ``None`` with ``n_step = 1`` or before the first step."""
        held = None if self.multi_step is None else self.multi_step._buffer
        if held is None:
            return None
        return {"batch_size": list(held.batch_size), "data": held.to_dict()}

    def load_state_dict(self, state: dict) -> None:
        # Checks first, so that a checkpoint that does not fit raises before anything changes.
        if (state["demo_buffer"] is None) != (self.demo_buffer is None):
            raise ValueError("checkpoint and learner differ in having a demonstration buffer "
                             f"(checkpoint: {state['demo_buffer'] is not None}, learner: "
                             f"{self.demo_buffer is not None})")
        if (state["planner_rng"] is None) != (self.planner is None):
            raise ValueError("checkpoint and learner differ in having a demonstrator")
        mine = {"outer": self.net.outer, "log_input": self.net.log_input}
        theirs = state.get("net_input")   # absent in checkpoints written before log_input
        if theirs is not None and dict(theirs) != mine:
            raise ValueError(f"checkpoint Q-network reads its input as (outer_input={theirs['outer']}, "
                             f"log_input={theirs['log_input']}), this learner's as (outer_input="
                             f"{mine['outer']}, log_input={mine['log_input']})")
        own, saved = self.loss.state_dict(), state["loss_module"]
        if own.keys() != saved.keys() and _net_shapes(own) == _net_shapes(saved):
            extra = sorted(set(saved) - set(own))[:1]
            raise ValueError(f"checkpoint Q-network's parameters have other names (e.g. {extra}): "
                             "it was written by another arrangement of the value network")
        if own.keys() != saved.keys() or any(
                tuple(own[k].shape) != tuple(saved[k].shape) for k in own):
            raise ValueError(f"checkpoint Q-network has parameter shapes {_net_shapes(saved)}, "
                             f"this learner's (hidden={self.hidden}, outer_input="
                             f"{self.net.outer}) {_net_shapes(own)}")
        if (state.get("belief") is None) != (self.belief is None):
            raise ValueError("checkpoint and learner differ in training the belief (learner.train_belief)")
        if int(state.get("n_step", 1)) != self.n_step:
            raise ValueError(f"checkpoint was trained with learner.n_step={state.get('n_step', 1)}, "
                             f"this learner has {self.n_step}")
        buffer = self._loaded_buffer(state["buffer"])
        demo_buffer = (self._loaded_buffer(state["demo_buffer"])
                       if self.demo_buffer is not None else None)
        self.loss.load_state_dict(state["loss_module"])
        self.optim.load_state_dict(state["optim"])
        self.egreedy.load_state_dict(state["egreedy"])
        if hasattr(self.target, "counter"):
            self.target.counter = int(state["target_counter"])
        self.rng.set_state(state["rng"])
        self.buffer, self.demo_buffer = buffer, demo_buffer
        if self.belief is not None:
            self.belief.update.load_state_dict(state["belief"])
            self.windows.load_state_dict(state["windows"])
        if self.mixer is not None:
            mask = state["demo_mask"]
            self.mixer.mask = None if mask is None else mask.to(device=self.device, dtype=torch.bool)
            self.mixer.started = int(state["demo_started"])
            self.planner.rng.set_state(state["planner_rng"])
        if self.multi_step is not None:
            window = state.get("n_step_window")
            self.multi_step._buffer = (None if window is None else TensorDict(
                window["data"], batch_size=window["batch_size"], device=self.device))
        self._owed = int(state["owed"])
        self.last_loss = float(state["last_loss"])
        self.episodes = int(state["episodes"])
        self.updates = int(state["updates"])

    def _loaded_buffer(self, state: dict) -> TensorDictReplayBuffer:
        """A new buffer of this learner's capacity holding what
        :func:`~dbelief.rl.replay.buffer_state` saved (checked first)."""
        if DEMO_BEST_KEY in self.stored_keys:
            state = with_demo_best(state, self.n_actions)
        return load_buffer_state(self._replay_buffer(self.buffer_size), state, self.stored_keys)


#: The choices of ``demo_margin_over``: the action the demonstrator took, or all it rated best.
MARGIN_OVER = ("shown", "best")


def check_demo_options(margin_over, tie_break="random") -> None:
    """A one-line ``ValueError`` naming ``learner.demo_margin_over`` unless ``margin_over`` is
    one of :data:`MARGIN_OVER`, or ``learner.demo_tie_break`` unless ``tie_break`` is one of the
    planner's :data:`~dbelief.rl.learners.qmdp.TIE_BREAKS` (checked here too, since without
    demonstrations there is no planner to check it)."""
    if margin_over not in MARGIN_OVER:
        raise ValueError(f"learner.demo_margin_over must be one of {MARGIN_OVER}, got {margin_over!r}")
    if tie_break not in TIE_BREAKS:
        raise ValueError(f"learner.demo_tie_break must be one of {TIE_BREAKS}, got {tie_break!r}")


def with_demo_best(state: dict, n_actions: int) -> dict:
    """A saved buffer (:func:`~dbelief.rl.replay.buffer_state`) with :data:`DEMO_BEST_KEY`:
    as saved, or, for a checkpoint written before the demonstrator's best actions were kept
    (2026-12-24), the shown action alone on the demonstrated rows, ``(n, A)`` bool, which is
    the margin those runs were trained with (DQfD's ``E = {a_E}``). Anything it cannot read
    is left for :func:`~dbelief.rl.replay.load_buffer_state` to reject."""
    packed = state.get("transitions") if isinstance(state, Mapping) else None
    if not isinstance(packed, Mapping) or DEMO_BEST_KEY in packed or not {"action", "demo"} <= set(packed):
        return state
    try:
        action, demo = unpack(packed["action"]).long(), unpack(packed["demo"]).bool()
        best = torch.nn.functional.one_hot(action.reshape(demo.shape), n_actions).bool()
    except (KeyError, TypeError, ValueError, RuntimeError, zlib.error):
        return state
    return {**state, "transitions": {**packed, DEMO_BEST_KEY: pack(best & demo.unsqueeze(-1))}}


def _net_shapes(loss_state: Mapping) -> list[tuple[int, ...]]:
    """The online network's parameter shapes in a ``DQNLoss`` state dict."""
    return [tuple(v.shape) for k, v in loss_state.items() if k.startswith("value_network_params")]

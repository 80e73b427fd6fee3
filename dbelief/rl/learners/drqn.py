"""DRQN: a recurrent Q-network trained on sequences, assembled from TorchRL's parts (model §7c).

The input at each step is chosen by the filter: a filter's belief ``belief_<attribute>``
(model §3, after the method's revision, model §6) with the context's features, as DQN reads
it (:class:`~dbelief.rl.learners.dqn.BeliefQNet`); or, with ``filter=none``, the raw
observation (:class:`~dbelief.rl.builders.ObservationTransform`: the one-hot observations and
the one-hot previous action) with the context's features, so that the network's hidden state is
the only memory of the episode. Parts: a ``GRUModule`` or ``LSTMModule`` between an input
layer and an ``MLP`` head, a ``QValueModule``, ``DQNLoss`` (double DQN, ``delay_value=True``)
run under ``set_recurrent_mode(True)`` on ``(batch, seq)`` slices that a ``SliceSampler``
draws from a ``TensorDictReplayBuffer``, ``SoftUpdate`` of the target network, and the
project's ``SeededEGreedy``. The env needs ``InitTracker`` (``is_init``) and the recurrent
module's ``TensorDictPrimer`` (the hidden state lives in the tensordict between steps):
:meth:`DRQNLearner.env_transforms` gives them, and
:func:`~dbelief.rl.builders.make_learner` appends them to the env.

Replay: every transition is stored with its episode's id (``"episode"``, unique over the
run) and its step in the episode (``"step"``), and the sampler reconstructs each episode from
those (``fragmented=True``: the ``B`` envs' transitions are interleaved in the storage), so a
slice never leaves its episode; a slice shorter than asked for (an episode near its end, or a
short one) is padded by TorchRL and its padding masked out of the loss. The hidden state that
a slice starts from is the one stored when the transition was collected (R2D2's "stored
state"), refreshed by ``burn_in`` steps of the current network where ``burn_in > 0``.

Demonstrations (as for DQN, :mod:`dbelief.rl.learners.dqn`): the first ``demo_episodes``
training episodes are played by the QMDP planner, kept in a buffer of their own, and a share
of every batch comes from it, with DQfD's large-margin loss on them. On a belief the planner
acts on the belief (``demo_rule: qmdp``). With ``filter=none`` the network has no belief, but
the demonstrator still needs one: the env then also runs the factored filter (model §3, under
the run's method), whose ``belief_<attribute>`` keys only the demonstrator reads. Its actions
are a function of the observation history, which the recurrent network can represent; a
demonstrator acting on the true state (``demo_rule: true_state``) is the other choice, and it
teaches actions that the history does not determine (a first run of it: 1 % success).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.data import Categorical, LazyTensorStorage, SliceSampler, TensorDictReplayBuffer
from torchrl.envs import InitTracker
from torchrl.modules import MLP, GRUModule, LSTMModule, QValueModule, set_recurrent_mode
from torchrl.objectives import DQNLoss, SoftUpdate, ValueEstimators

from dbelief.rl.learners.base import EpsilonSchedule, ReplayLearner, SeededEGreedy, check_positive, demo_rows
from dbelief.rl.learners.dqn import (DEMO_BEST_KEY, DemonstrationMarginLoss, DemonstrationMixer,
                                    check_demo_options, with_demo_best)
from dbelief.rl.belief_windows import CARRY_KEY, WINDOW_KEY, trained_belief
from dbelief.rl.finite import checked_step
from dbelief.rl.learners.qmdp import QMDPPlanner
from dbelief.rl.replay import buffer_state, load_buffer_state
from dbelief.rl.transforms import CONTEXT_KEY, INIT_KEY, belief_key

__all__ = ["DRQNLearner", "InputFeatures", "CELLS"]

#: The recurrent cells offered (``learner.cell``).
CELLS = ("gru", "lstm")
_FEATURES, _EMBEDDING = "drqn_features", "drqn_embedding"
_EPISODE, _STEP, _MASK = "episode", "step", ("collector", "mask")


class InputFeatures(nn.Module):
    """The recurrent cell's input at each step: ``[v_1, ..., v_k, context_features[c]]``
    (fetch on a belief: ``[b_x, b_y, b_l, onehot(d), h]``; with ``filter=none``:
    ``[onehot(o_x), onehot(o_y), onehot(o_l), onehot(a_prev), onehot(d), h]``).

    Args:
        context_features: ``(C, F)``, how the network sees each context (a model's
            ``context_features``); ``None``: the inputs alone.
        mlp: a module applied to that concatenation (``None``: none).

    Shapes: each input ``(*batch, M_i)`` float, then (with ``context_features``) the context
    ``(*batch,)`` int → ``(*batch, Σ M_i + F)`` (then ``mlp``'s width); ``*batch`` is
    ``(B,)`` when acting and ``(N, T)`` on a batch of slices.
    """

    def __init__(self, context_features: torch.Tensor | None = None, mlp: nn.Module | None = None):
        super().__init__()
        # A plain tensor, not a buffer: the loss module's parameters are the network's alone.
        self.table = None if context_features is None else torch.as_tensor(context_features,
                                                                           dtype=torch.float32)
        self.mlp = mlp

    def forward(self, *inputs: torch.Tensor) -> torch.Tensor:
        if self.table is None:
            x = torch.cat(inputs, dim=-1)
        else:
            *values, context = inputs
            table = self.table.to(device=context.device, dtype=values[0].dtype)
            x = torch.cat([*values, table[context.long()]], dim=-1)
        return x if self.mlp is None else self.mlp(x)


class DRQNLearner(ReplayLearner):
    """Deep recurrent Q-learning (Hausknecht & Stone 2015) behind the loop's interface.

    :attr:`policy` is ``TensorDictSequential(value network, SeededEGreedy)``, followed by
    the :class:`~dbelief.rl.learners.dqn.DemonstrationMixer` where ``demo_episodes > 0``.
    The value network is ``InputFeatures → GRU/LSTM → MLP → QValueModule``; acting, it runs one
    step at a time on ``(B,)`` with its hidden state read from the root tensordict
    (``drqn_h``, and ``drqn_c`` for the LSTM, ``(B, 1, hidden_size)``) and written to
    ``("next", ...)``, and zeroed where ``is_init`` marks an episode's first step.

    Each loop step stores the ``B`` transitions; once ``learning_starts`` are stored, one
    gradient step per ``transitions_per_update`` new ones, on ``batch_size`` slices of
    ``burn_in + seq_len`` steps (:meth:`_sample`), each the sum of ``DQNLoss``'s TD(0)
    loss over the slice's last ``seq_len`` real steps (:meth:`loss_of`), plus the margin loss
    on the demonstrated ones. A terminated transition does not bootstrap, a truncated one
    does (as in model §7).

    Args:
        sizes, n_actions, total_episodes, seed, device, model, horizon, joint_key: given by
            :func:`~dbelief.rl.builders.make_learner` (``sizes``: the belief attributes' sizes,
            ``None`` with ``filter=none``).
        observation_key, observation_size: with ``filter=none`` (``make_learner`` passes
            them): the key and width of the raw observation features; ``None``: read a belief.
        cell: ``"gru"`` or ``"lstm"``.
        hidden_size: the recurrent state's width.
        input_hidden: widths of an MLP between the features and the cell (``[]``: none).
        head_hidden: widths of the MLP head from the cell's output to the Q-values.
        seq_len: steps of each slice that the loss is taken on (>= 1).
        burn_in: steps before them that only refresh the hidden state (0 <= burn_in < seq_len).
        batch_size: slices per update.
        buffer_size: replay capacity (transitions).
        learning_starts: transitions stored before the first update.
        transitions_per_update: one gradient step per this many stored transitions.
        lr, gamma, double_dqn, loss_function, tau, grad_clip: Adam's learning rate, the TD
            discount, the online network choosing the target's action, the TD distance
            (``l2``, ``l1``, ``smooth_l1``), ``SoftUpdate``'s ``tau``, the max gradient norm.
        epsilon_start, epsilon_end, epsilon_fraction: ε linear over this fraction of the
            training episodes (:class:`~dbelief.rl.learners.base.EpsilonSchedule`).
        demo_episodes, demo_ratio, demo_margin, demo_margin_over, demo_tie_break,
        demo_loss_weight, demo_attributes: as for
            :class:`~dbelief.rl.learners.dqn.DQNLearner`.
        demo_rule: the demonstrator's rule (``qmdp``, ``mls``, ``true_state``); with
            ``filter=none`` a ``qmdp`` or ``mls`` demonstrator plans on a factored belief that
            the env computes for it alone (:func:`~dbelief.rl.builders.make_env`).
        train_belief, belief_window, belief: the TD loss also trains the env's belief, as for
            :class:`~dbelief.rl.learners.dqn.DQNLearner` (docs/model.md §7d): each stored
            step keeps its window, and every step of a sampled slice gets its belief
            recomputed from it; not with ``filter=none`` (there is no belief to train).
    """

    name = "drqn"
    reads_observations = True

    def __init__(
        self,
        sizes: Mapping[str, int] | None = None,
        n_actions: int = 4,
        total_episodes: int = 1000,
        observation_key: str = "observation",
        observation_size: int | None = None,
        cell: str = "gru",
        hidden_size: int = 64,
        input_hidden: Sequence[int] = (64,),
        head_hidden: Sequence[int] = (64,),
        seq_len: int = 16,
        burn_in: int = 0,
        batch_size: int = 32,
        buffer_size: int = 100_000,
        learning_starts: int = 2_000,
        transitions_per_update: int = 64,
        lr: float = 1e-3,
        gamma: float = 0.99,
        double_dqn: bool = True,
        loss_function: str = "smooth_l1",
        tau: float = 0.005,
        grad_clip: float | None = 10.0,
        epsilon_start: float = 0.2,
        epsilon_end: float = 0.01,
        epsilon_fraction: float = 0.5,
        demo_episodes: int = 0,
        demo_rule: str = "qmdp",
        demo_ratio: float = 0.25,
        demo_margin: float = 0.8,
        demo_margin_over: str = "shown",
        demo_tie_break: str = "random",
        demo_loss_weight: float = 1.0,
        demo_attributes: Sequence[str] | None = None,
        train_belief: bool = False,
        belief_window: int = 2,
        belief=None,
        seed: int = 0,
        device=None,
        model=None,
        horizon: int | None = None,
        joint_key: str | None = None,
    ):
        if cell not in CELLS:
            raise ValueError(f"learner.cell must be one of {', '.join(CELLS)}, got {cell!r}")
        for name, v in (("hidden_size", hidden_size), ("seq_len", seq_len),
                        ("batch_size", batch_size), ("buffer_size", buffer_size),
                        ("transitions_per_update", transitions_per_update)):
            check_positive(name, v, integer=True)
        for name, widths in (("input_hidden", input_hidden), ("head_hidden", head_hidden)):
            for i, w in enumerate(widths):
                check_positive(f"{name}[{i}]", w, integer=True)
        if isinstance(burn_in, bool) or not isinstance(burn_in, int) or not 0 <= burn_in < seq_len:
            raise ValueError(f"learner.burn_in must be an integer with 0 <= burn_in < seq_len "
                             f"({seq_len}), got {burn_in!r}")
        check_positive("lr", lr)
        if not 0 <= float(gamma) <= 1:
            raise ValueError(f"learner.gamma must be in [0, 1], got {gamma!r}")
        if loss_function not in ("l2", "l1", "smooth_l1"):
            raise ValueError(f"learner.loss_function must be l2, l1 or smooth_l1, got {loss_function!r}")
        if not 0 < float(tau) <= 1:
            raise ValueError(f"learner.tau must be in (0, 1], got {tau!r}")
        if grad_clip is not None:
            check_positive("grad_clip", grad_clip)
        if not (isinstance(learning_starts, int) and learning_starts >= 0):
            raise ValueError(f"learner.learning_starts must be an integer >= 0, got {learning_starts!r}")
        if buffer_size < batch_size * (burn_in + seq_len):
            raise ValueError(f"learner.buffer_size ({buffer_size}) must hold one batch, "
                             f"batch_size * (burn_in + seq_len) = {batch_size * (burn_in + seq_len)}")
        if not (isinstance(demo_episodes, int) and demo_episodes >= 0):
            raise ValueError(f"learner.demo_episodes must be an integer >= 0, got {demo_episodes!r}")
        if not 0.0 <= float(demo_ratio) <= 1.0:
            raise ValueError(f"learner.demo_ratio must be in [0, 1], got {demo_ratio!r}")
        check_demo_options(demo_margin_over, demo_tie_break)
        if float(demo_margin) < 0 or float(demo_loss_weight) < 0:
            raise ValueError("learner.demo_margin and learner.demo_loss_weight must be >= 0, got "
                             f"{demo_margin!r}, {demo_loss_weight!r}")
        raw = observation_size is not None
        if demo_episodes and model is None:
            raise ValueError("learner.demo_episodes > 0 needs the model for the QMDP planner")
        if not raw and sizes is None:
            if model is None:
                raise ValueError("sizes, model or observation_size is needed: what the network reads")
            sizes = model.sizes

        self.device = torch.device(device or "cpu")
        self.n_actions, self.cell = int(n_actions), cell
        self.seq_len, self.burn_in = int(seq_len), int(burn_in)
        self.batch_size, self.buffer_size = int(batch_size), int(buffer_size)
        self.learning_starts = max(int(learning_starts), self.batch_size * (self.burn_in + self.seq_len))
        self.transitions_per_update = int(transitions_per_update)
        self.grad_clip = grad_clip
        context = [] if model is None else [CONTEXT_KEY]
        if raw:
            self.value_keys = [observation_key, *context]
            n_values = int(observation_size)
        else:
            self.value_keys = [belief_key(a) for a in sizes] + context
            n_values = sum(sizes.values())
        table = None if model is None else torch.as_tensor(model.context_features)
        n_in = n_values + (0 if table is None else table.shape[1])
        self.hidden_keys = ["drqn_h", "drqn_c"] if cell == "lstm" else ["drqn_h"]

        # The network's initial weights come from the learner's seed, whatever the global RNG.
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(int(seed))
            pre = (MLP(in_features=n_in, out_features=input_hidden[-1], num_cells=list(input_hidden[:-1]),
                       activation_class=nn.ReLU, activate_last_layer=True)
                   if input_hidden else None)
            features = InputFeatures(table, pre)
            rnn_in = input_hidden[-1] if input_hidden else n_in
            rnn_cls = LSTMModule if cell == "lstm" else GRUModule
            self.rnn = rnn_cls(input_size=rnn_in, hidden_size=int(hidden_size),
                               in_keys=[_FEATURES, *self.hidden_keys],
                               out_keys=[_EMBEDDING, *[("next", k) for k in self.hidden_keys]],
                               device=self.device)
            head = MLP(in_features=int(hidden_size), out_features=self.n_actions,
                       num_cells=list(head_hidden), activation_class=nn.ReLU)
        self._features = TensorDictModule(features.to(self.device), in_keys=self.value_keys,
                                          out_keys=[_FEATURES])
        self._head = TensorDictModule(head.to(self.device), in_keys=[_EMBEDDING], out_keys=["action_value"])
        spec = Categorical(self.n_actions, device=self.device)
        self.value_net = TensorDictSequential(
            self._features, self.rnn, self._head, QValueModule(action_space="categorical", spec=spec))
        # The loss's network: the same parameters, with the cell's hidden outputs written to
        # keys of their own, so that the transitions' stored ("next", hidden) entries survive
        # the online pass (the next states' pass starts from them, :meth:`loss_of`).
        self._scratch = [f"_{k}_out" for k in self.hidden_keys]
        kw = {"lstm" if cell == "lstm" else "gru": self.rnn.lstm if cell == "lstm" else self.rnn.gru}
        self._loss_rnn = rnn_cls(in_keys=[_FEATURES, *self.hidden_keys],
                                 out_keys=[_EMBEDDING, *self._scratch], **kw)
        self.loss_net = TensorDictSequential(
            self._features, self._loss_rnn, self._head, QValueModule(action_space="categorical", spec=spec))
        self.loss = DQNLoss(self.loss_net, loss_function=loss_function, delay_value=True,
                            double_dqn=bool(double_dqn), action_space="categorical", reduction="none")
        self.loss.make_value_estimator(ValueEstimators.TD0, gamma=float(gamma))
        self.target = SoftUpdate(self.loss, tau=float(tau))
        self._params = list(self.loss.parameters())
        # learner.train_belief: the TD loss also trains the env's filter and revision, through
        # each stored step's window of the recursion (dbelief.rl.belief_windows), as for DQN.
        self.train_belief = bool(train_belief)
        self.belief, self.windows, self.belief_params = None, None, []
        if self.train_belief:
            self.windows, self.belief_params = trained_belief(None if raw else belief, belief_window)
            self.belief = belief
        self.optim = torch.optim.Adam(
            [{"params": self._params}] + ([{"params": self.belief_params}] if self.belief_params else []),
            lr=float(lr))

        # One generator for all of the learner's draws: the slices, then ε-greedy's.
        self.rng = torch.Generator(device=self.device).manual_seed(int(seed))
        self.schedule = EpsilonSchedule(epsilon_start, epsilon_end, epsilon_fraction, total_episodes)
        self.egreedy = SeededEGreedy(spec, float(epsilon_start), generator=self.rng)
        self.buffer = self._replay_buffer()
        self.demo_buffer = self._replay_buffer() if demo_episodes else None
        self.demo_ratio = float(demo_ratio)
        self.stored_keys = [*self.value_keys, *self.hidden_keys, INIT_KEY, "action", "demo",
                            *([DEMO_BEST_KEY] if demo_episodes else []), _EPISODE, _STEP,
                            *[("next", k) for k in (*self.value_keys, "reward", "done", "terminated")],
                            *([WINDOW_KEY, CARRY_KEY] if self.windows is not None else [])]
        self.planner = (QMDPPlanner(model, None if raw else sizes, self.n_actions, seed=seed,
                                    device=self.device, rule=demo_rule, horizon=horizon,
                                    joint_key=joint_key, attributes=demo_attributes,
                                    tie_break=demo_tie_break)
                        if demo_episodes else None)
        self.mixer = (DemonstrationMixer(self.planner.policy, demo_episodes, self.n_actions,
                                         ties=demo_margin_over == "best", device=self.device)
                      if demo_episodes else None)
        self.demonstrates = self.mixer is not None
        # The margin loss reads the "action_value" of a recurrent pass over the slices (run in
        # loss_of on a copy, since DQNLoss does not hand out its own), through a module that
        # passes that entry on.
        passthrough = TensorDictModule(nn.Identity(), in_keys=["action_value"], out_keys=["action_value"])
        self.margin_loss = (DemonstrationMarginLoss(passthrough, margin=float(demo_margin),
                                                    weight=float(demo_loss_weight))
                            if float(demo_margin) > 0 and demo_episodes else None)
        self._policy = TensorDictSequential(
            self.value_net, self.egreedy, *([self.mixer] if self.mixer is not None else []))
        self._owed = 0
        self._episode: torch.Tensor | None = None  # (B,) id of each env's running episode
        self._step: torch.Tensor | None = None  # (B,) step of each env's running episode
        self._next_episode = 0
        self.episodes = 0
        self.last_loss = float("nan")
        self.keep_replay = True  # checkpoint.replay: the agent's transitions in state_dict()

    def _replay_buffer(self) -> TensorDictReplayBuffer:
        sampler = SliceSampler(slice_len=self.burn_in + self.seq_len, traj_key=_EPISODE, step_key=_STEP,
                               fragmented=True, strict_length=False, output_layout="batch_time")
        return TensorDictReplayBuffer(storage=LazyTensorStorage(self.buffer_size, device=self.device),
                                      sampler=sampler, generator=self.rng)

    # ------------------------------------------------------------------ env, acting
    def env_transforms(self) -> list:
        """``InitTracker`` (``is_init``: the hidden state is zeroed at an episode's first step)
        and the cell's ``TensorDictPrimer`` (the hidden state, zero at a reset), new each call."""
        return [InitTracker(init_key=INIT_KEY), self.rnn.make_tensordict_primer()]

    @property
    def policy(self) -> TensorDictSequential:
        return self._policy

    # ------------------------------------------------------------------ learning
    def update(self, transition: TensorDictBase) -> None:
        B = transition.batch_size[0]
        if self._episode is None:  # the first step: B fresh episodes
            self._episode = torch.arange(B, device=self.device)
            self._step = torch.zeros(B, dtype=torch.long, device=self.device)
            self._next_episode = B
        demo = self._demo_mask(B)
        transition.set("demo", demo.clone())
        transition.set(_EPISODE, self._episode)
        transition.set(_STEP, self._step)
        if self.windows is not None:
            self.windows.attach(transition)
        self._store(transition.select(*self.stored_keys), demo)
        done = transition.get(("next", "done")).reshape(B)
        if self.mixer is not None:
            self.mixer.advance(done)
        # The envs that are done start a new episode, with a new id, at step 0.
        new = done.long().cumsum(0) - 1 + self._next_episode
        self._episode = torch.where(done, new, self._episode)
        self._next_episode += int(done.sum())
        self._step = torch.where(done, 0, self._step + 1)
        self._learn(B)

    def _sample(self) -> TensorDictBase:
        """``batch_size`` slices, batch ``(N, burn_in + seq_len)``: from the demonstrations in
        proportion to their share of what is stored, but at least ``demo_ratio`` of them while
        there are any (as :meth:`DQNLearner._sample`), each slice within one episode, padded where
        the episode ends before it does (``("collector", "mask")`` False there)."""
        L = self.burn_in + self.seq_len
        n_demo = len(self.demo_buffer) if self.demo_buffer is not None else 0
        k = demo_rows(n_demo, len(self.buffer), self.demo_ratio, self.batch_size)
        parts = []
        if k:
            parts.append(self.demo_buffer.sample(k * L))
        if k < self.batch_size:
            parts.append(self.buffer.sample((self.batch_size - k) * L))
        keys = [*self.stored_keys, _MASK]
        parts = [p.select(*keys) for p in parts]
        return parts[0] if len(parts) == 1 else torch.cat(parts, 0)

    def _prepare(self, batch: TensorDictBase) -> tuple[TensorDictBase, torch.Tensor]:
        """The loss's input from a :meth:`_sample` batch: its last ``seq_len`` steps, with the
        hidden state entering the first of them (the stored one, or after ``burn_in`` steps of
        the current network from it) at the root, the state after that step (the current
        network's) under ``"next"``, where the next states' pass starts; and the ``(N, T)``
        mask of the real steps. The hidden state is zero at an episode's first step."""
        b = self.burn_in
        first = batch.get(_STEP)[:, b] == 0  # (N,): the slice's training part starts an episode
        with torch.no_grad():
            if b:
                prefix = batch[:, :b].select(*self.value_keys, *self.hidden_keys).clone()
                prefix.set(INIT_KEY, torch.zeros(*prefix.batch_size, 1, dtype=torch.bool, device=self.device))
                with set_recurrent_mode(True):
                    self._features(prefix)
                    self._loss_rnn(prefix)
                h_in = [prefix.get(k)[:, -1] for k in self._scratch]  # (N, layers, H)
            else:
                h_in = [batch.get(k)[:, 0] for k in self.hidden_keys]
            h_in = [torch.where(first.view(-1, 1, 1), torch.zeros_like(h), h) for h in h_in]
            step = batch[:, b].select(*self.value_keys).clone()
            for k, h in zip(self.hidden_keys, h_in):
                step.set(k, h)
            step.set(INIT_KEY, torch.zeros(step.batch_size[0], 1, dtype=torch.bool, device=self.device))
            with set_recurrent_mode(False):
                self._features(step)
                self._loss_rnn(step)
            h_next = [step.get(k) for k in self._scratch]
        td = batch[:, b:].clone()
        N, T = td.batch_size
        for k, h0, h1 in zip(self.hidden_keys, h_in, h_next):
            # Only step 0's state is read in recurrent mode (no is_init inside a slice).
            td.set(k, h0.unsqueeze(1).expand(N, T, *h0.shape[1:]).clone())
            td.set(("next", k), h1.unsqueeze(1).expand(N, T, *h1.shape[1:]).clone())
        init = torch.zeros(N, T, 1, dtype=torch.bool, device=self.device)
        init[:, 0] = True
        td.set(INIT_KEY, init)
        td.set(("next", INIT_KEY), torch.zeros_like(init))
        mask = td.get(_MASK)
        return td, mask

    def loss_of(self, batch: TensorDictBase) -> torch.Tensor:
        """The update's loss on a :meth:`_sample` batch (:meth:`_prepare` first): the mean over
        the real steps of ``DQNLoss``'s TD(0) loss ``ℓ(Q(h_t, a_t), r_t + γ (1 − terminated)
        Q_target(h_{t+1}, argmax_a Q(h_{t+1}, a)))`` in recurrent mode (``Q(h_t, ·)`` is the
        network's output after the slice's steps up to ``t``), plus where ``demo_margin > 0``
        the margin loss on the demonstrated steps. With ``train_belief`` every step's belief is
        first recomputed from its own window (docs/model.md §7d), so the loss is a function of
        the filter's and the revision's parameters too."""
        if self.windows is not None:
            batch = self.windows.beliefs(batch)
        td, mask = self._prepare(batch)
        with set_recurrent_mode(True):
            per_step = self.loss(td).get("loss")  # (N, T)
            loss = (per_step * mask).sum() / mask.sum().clamp_min(1)
            if self.margin_loss is not None:
                demo = td.get("demo") & mask
                if bool(demo.any()):
                    shown = td.select(*self.value_keys, *self.hidden_keys, INIT_KEY).clone()
                    self.loss_net(shown)
                    shown.set(DEMO_BEST_KEY, td.get(DEMO_BEST_KEY))
                    shown.set("demo", demo)
                    loss = loss + self.margin_loss(shown).get("loss_margin")
        return loss

    def _gradient_step(self, batch: TensorDictBase) -> None:
        loss = self.loss_of(batch)
        checked_step(self.optim, loss, self._params + self.belief_params, self.grad_clip, "DRQN",
                     self.updates + 1)
        self.target.step()
        self.updates += 1
        self.last_loss = loss.detach()

    def set_progress(self, episodes: int) -> None:
        self.episodes = int(episodes)
        self.egreedy.set_eps(self.schedule(self.episodes))

    # ------------------------------------------------------------------ reporting, state
    @property
    def epsilon(self) -> float:
        return float(self.egreedy.eps)

    def metrics(self) -> dict[str, float]:
        return {"epsilon": round(self.epsilon, 4), "loss": round(float(self.last_loss), 5),
                "buffer": self.stored, "demo_episodes_played": self.demo_started}

    def state_dict(self) -> dict:
        """Everything a resumed run needs to be the same run: the networks (online and target,
        in the loss module), the optimizer, ε, the generator, the replay buffers at their
        filled length, packed (:func:`~dbelief.rl.replay.buffer_state`), the episode ids and
        steps of the running episodes, the demonstration bookkeeping and the counters. Tensors
        and plain values only (``torch.load(weights_only=True)``). With :attr:`keep_replay`
        false (``checkpoint.replay=false``) the agent's transitions are left out, as DQN's."""
        mask = None if self.mixer is None or self.mixer.mask is None else self.mixer.mask.cpu().clone()
        return {
            "loss_module": {k: v.clone() for k, v in self.loss.state_dict().items()},
            "optim": self.optim.state_dict(),
            "eps": float(self.egreedy.eps),
            "rng": self.rng.get_state(),
            "buffer": buffer_state(self.buffer, keep=self.keep_replay),
            "demo_buffer": None if self.demo_buffer is None else buffer_state(self.demo_buffer),
            "demo_mask": mask,
            "demo_started": self.demo_started,
            "belief": None if self.belief is None else self.belief.update.state_dict(),
            "windows": None if self.windows is None else self.windows.state_dict(),
            "planner_rng": None if self.planner is None else self.planner.rng.get_state(),
            "episode": None if self._episode is None else self._episode.cpu().clone(),
            "step": None if self._step is None else self._step.cpu().clone(),
            "next_episode": self._next_episode,
            "owed": self._owed,
            "last_loss": float(self.last_loss),
            "episodes": self.episodes,
            "updates": self.updates,
        }

    def load_state_dict(self, state: dict) -> None:
        if (state["demo_buffer"] is None) != (self.demo_buffer is None):
            raise ValueError("checkpoint and learner differ in having a demonstration buffer")
        own, saved = self.loss.state_dict(), state["loss_module"]
        if own.keys() != saved.keys() or any(tuple(own[k].shape) != tuple(saved[k].shape) for k in own):
            raise ValueError("checkpoint recurrent Q-network does not have this learner's shapes "
                             f"(cell={self.cell}, hidden sizes)")
        if (state.get("belief") is None) != (self.belief is None):
            raise ValueError("checkpoint and learner differ in training the belief (learner.train_belief)")
        self.loss.load_state_dict(saved)
        self.optim.load_state_dict(state["optim"])
        self.egreedy.set_eps(float(state["eps"]))
        self.rng.set_state(state["rng"])
        self.buffer = self._loaded_buffer(state["buffer"])
        if self.demo_buffer is not None:
            self.demo_buffer = self._loaded_buffer(state["demo_buffer"])
        if self.mixer is not None:
            mask = state["demo_mask"]
            self.mixer.mask = None if mask is None else mask.to(device=self.device, dtype=torch.bool)
            self.mixer.started = int(state["demo_started"])
            self.planner.rng.set_state(state["planner_rng"])
        if self.belief is not None:
            self.belief.update.load_state_dict(state["belief"])
            self.windows.load_state_dict(state["windows"])
        self._episode = None if state["episode"] is None else state["episode"].to(self.device)
        self._step = None if state["step"] is None else state["step"].to(self.device)
        self._next_episode = int(state["next_episode"])
        self._owed = int(state["owed"])
        self.last_loss = float(state["last_loss"])
        self.episodes = int(state["episodes"])
        self.updates = int(state["updates"])

    def _loaded_buffer(self, state: dict) -> TensorDictReplayBuffer:
        """A new buffer of this learner's holding what :func:`~dbelief.rl.replay.buffer_state`
        saved, at the same storage positions and with the same write position (checked first)."""
        if DEMO_BEST_KEY in self.stored_keys:
            state = with_demo_best(state, self.n_actions)
        return load_buffer_state(self._replay_buffer(), state, self.stored_keys)

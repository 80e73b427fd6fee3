"""The QMDP planner: the fully observable MDP's Q-values weighted by the belief.

QMDP (Littman, Cassandra & Kaelbling 1995) assumes that all uncertainty disappears after one
step, so it values an action under a belief as the belief-average of the MDP's Q-values. It
needs no training: it shows what each method's beliefs (model §6) are worth to a policy that
knows the model, and it is the demonstrator of the DQN learner (``dbelief.rl.learners.dqn``).
It plans on any :class:`~dbelief.core.model.FactoredPOMDP`
(:func:`~dbelief.core.planning.value_iteration`).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from dbelief.core.planning import product_of_marginals, value_iteration
from dbelief.rl.learners.base import Learner, greedy, tied_best
from dbelief.rl.transforms import CONTEXT_KEY, belief_key

__all__ = ["QMDPPlanner", "QMDPActor", "RULES", "TIE_BREAKS"]

#: How the planner reads the state: the belief-weighted Q (QMDP), the Q of the belief's most
#: likely hidden state (MLS), or the Q of the true hidden state (the fully observable optimum).
RULES = ("qmdp", "mls", "true_state")

#: How the planner chooses among actions tied at its best value: uniformly at random, or the
#: one whose observation tells most about the hidden state (:meth:`QMDPPlanner.information`),
#: at random among those equally informative.
TIE_BREAKS = ("random", "information")

#: Information below this (nats) counts as none: an observation that does not depend on the
#: state has 0 in exact arithmetic, and its rounding must not order the actions.
_NO_INFORMATION = 1e-12


class QMDPActor(TensorDictModuleBase):
    """The planner's policy: the argmax of :meth:`QMDPPlanner.q_values`, ties broken at random
    (the planner's generator). Reads :attr:`QMDPPlanner.in_keys`; writes ``"action"`` and
    ``"action_value"`` ``(B, A)`` float64. A planner has nothing to explore for: it acts the
    same under every exploration type."""

    out_keys = ["action", "action_value"]

    def __init__(self, planner: QMDPPlanner):
        super().__init__()
        self.in_keys = list(planner.in_keys)
        self.planner = planner

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        planner = self.planner
        q = planner.q_values(tensordict)
        score = q
        if planner.tie_break == "information":
            score = planner.information(tensordict).masked_fill(~tied_best(q), float("-inf"))
        return tensordict.update({"action": greedy(score, planner.rng), "action_value": q})


class QMDPPlanner(Learner):
    """Each step, the action maximizing ``Σ_n b(n) · Q(a, c, n)``.

    ``Q`` is :func:`~dbelief.core.planning.value_iteration` on the model (``horizon`` steps:
    the env's ``max_steps``, which :func:`~dbelief.rl.builders.make_learner` passes); ``c`` is
    the context (``"context"``, observed exactly) and ``b(n)`` the belief over the model's
    hidden states: the joint under ``joint_key`` where the filter carries one (the exact
    filter's ``"belief_cell"``), else the product of the marginals on each hidden state,
    ``Π_i b_i(states[n, i])`` over the model's attributes (or those of ``attributes``),
    renormalized (uniform over the hidden states where the product puts no mass on any).
    Ties are broken uniformly at random, or (``tie_break="information"``) toward the action
    whose observation is expected to tell most about the hidden state (:meth:`information`).
    QMDP assumes the state is known after one step, so it values every Check of RockSample
    the same, a rock already known as much as one never checked; the information rule makes
    it check the rock whose reading is worth most, an ordering QMDP's values cannot express.

    ``rule="mls"`` is the most-likely-state heuristic instead (Cassandra et al. 1996): the MDP's
    best action in the single most probable hidden state. QMDP weighs every state the belief
    allows, so a belief that stays broad (the revision methods mix ``b*`` in at every step)
    makes any Move look like a likely collision, and it turns in place; MLS commits to one state.

    Args:
        model: the :class:`~dbelief.core.model.FactoredPOMDP` to plan on.
        sizes: number of values of each belief attribute (checked against the model's).
        n_actions: size of the action space (checked against the model's).
        total_episodes: unused (a planner does not train).
        seed: seed of the tie-breaking generator.
        device: torch device of the Q-values.
        rule: ``"qmdp"`` (belief-weighted Q), ``"mls"`` (Q of the most likely hidden state) or
            ``"true_state"`` (Q of the true hidden state: the fully observable optimal policy,
            which reads ``("state", <attribute>)`` and so needs an env made with
            ``return_state=True``).
        horizon: the planning horizon (the env's ``max_steps``).
        joint_key: the tensordict key of a joint belief ``(B, N)`` over the model's hidden
            states, or ``None``: the product of the marginals.
        attributes: the attributes whose marginals make that product (default: all the
            model's). dbelief 0.1's fetch planner used ``["x", "y"]``: a cell
            fixes its area, and ``b_l`` was left out.
        tie_break: ``"random"`` or ``"information"`` (:data:`TIE_BREAKS`).

    Examples:
        >>> from dbelief.domains.fetch import FetchMap
        >>> m = FetchMap(map=["1#2", "hhh"], areas="12h", hall="h", target=[0, 0], object=[0, 2])
        >>> planner = QMDPPlanner(m.model(), horizon=50)
        >>> tuple(planner.q.shape)  # (actions, contexts, hidden states)
        (4, 8, 5)
    """

    name = "qmdp"

    def __init__(
        self,
        model,
        sizes: Mapping[str, int] | None = None,
        n_actions: int | None = None,
        total_episodes: int = 0,
        seed: int = 0,
        device=None,
        rule: str = "qmdp",
        horizon: int | None = None,
        joint_key: str | None = None,
        attributes: Sequence[str] | None = None,
        tie_break: str = "random",
    ):
        if rule not in RULES:
            raise ValueError(f"rule must be one of {RULES}, got {rule!r}")
        if tie_break not in TIE_BREAKS:
            raise ValueError(f"tie_break must be one of {TIE_BREAKS}, got {tie_break!r}")
        if not hasattr(model, "states") or not hasattr(model, "successor"):
            raise ValueError(f"model must be a FactoredPOMDP, got {type(model).__name__}")
        if sizes is not None and dict(sizes) != dict(model.sizes):
            raise ValueError(f"sizes {dict(sizes)} do not match the model's {dict(model.sizes)}")
        if n_actions is not None and n_actions != model.n_actions:
            raise ValueError(f"n_actions must be the model's {model.n_actions}, got {n_actions!r}")
        if horizon is None:
            raise ValueError("horizon is needed: the env's max_steps (make_learner passes it)")
        if isinstance(horizon, bool) or not isinstance(horizon, int) or horizon < 1:
            raise ValueError(f"horizon must be an integer >= 1, got {horizon!r}")
        if attributes is None:
            attributes = model.attributes
        if isinstance(attributes, str) or not attributes or not set(attributes) <= set(model.attributes):
            raise ValueError(f"attributes must be a non-empty list of the model's attributes "
                             f"{list(model.attributes)}, got {attributes!r}")
        self.attributes = tuple(attributes)
        self.rule, self.model, self.joint_key, self.tie_break = rule, model, joint_key, tie_break
        self.horizon = int(horizon)
        self.device = torch.device(device or "cpu")
        A, C, N = model.n_actions, model.n_contexts, model.n_states
        self.n_actions, self.n_contexts = A, C
        self._q = None   # value iteration runs on first use (the q property)
        self._states = model.states.to(self.device)
        # The hidden state of each true state: the states' mixed-radix codes, sorted.
        radix = torch.tensor([model.sizes[a] for a in model.attributes], dtype=torch.long)
        self._place = torch.cat([torch.cumprod(radix.flip(0), 0).flip(0)[1:],
                                 torch.ones(1, dtype=torch.long)]).to(self.device)
        self._codes, self._order = (self._states * self._place).sum(-1).sort()
        # The hidden states' values of the product's attributes, in their order: (N, len(attributes)).
        self._product_states = self._states[:, [model.attributes.index(a) for a in self.attributes]]
        # Every combination of all the attributes' values, the first attribute's changing
        # fastest (RockSample's rock configurations): the product of the marginals is then
        # their outer product.
        first_fastest = torch.cat([torch.ones(1, dtype=torch.long), torch.cumprod(radix, 0)[:-1]])
        self._outer = self.attributes == tuple(model.attributes) and torch.equal(
            (self._states.cpu() * first_fastest).sum(-1), torch.arange(int(radix.prod())))
        self.rng = torch.Generator(device=self.device)
        self.rng.manual_seed(int(seed))
        if tie_break == "information":
            # Per attribute: its factored transition and observation model over every (a, c),
            # (A, C, M, M) and (A, C, M, O), and each observation row's entropy (A, C, M).
            T = model.factored_transition()
            self._sensing = {}
            for a in model.attributes:
                Z = model.observation[a].expand(A, C, -1, -1).to(self.device)
                H = -torch.special.xlogy(Z, Z).sum(-1)
                self._sensing[a] = (T[a].to(self.device), Z, H)
        self._policy = QMDPActor(self)

    @property
    def q(self) -> torch.Tensor:
        """``Q(a, c, n)`` ``(A, C, N)`` float64: :func:`~dbelief.core.planning.value_iteration`
        over ``horizon`` steps, computed on first use. ``python -m dbelief.train`` asks for it
        before it opens the run dir (so its time stays out of ``timing.json``); re-evaluating a
        DQN run never does, and does not pay for its demonstrator (15–27 min and 10.9 GB on
        RockSample(15, 15) on this project's machine)."""
        if self._q is None:
            self._set_q(value_iteration(self.model, self.horizon).to(self.device))
        return self._q

    def _set_q(self, q: torch.Tensor) -> None:
        self._q = q
        self._bind_q()

    def _bind_q(self) -> None:
        # Actions whose Q(a, c, ·) are the same column (RockSample's Checks, under the MDP's
        # full knowledge) have equal belief averages in exact arithmetic, but a product can
        # round them apart in the last bit, and greedy() would then read a strict order into
        # it and repeat one of them where a random tie-break would not (RS(7,8) seed 0: 8.38
        # against 12.72, docs/results_rocksample.md). So each action reads the average of the
        # first action with its column: (C, A) indices.
        same = []
        for c in range(self.q.shape[1]):
            column = torch.unique(self.q[:, c, :], dim=0, return_inverse=True)[1].tolist()
            same.append([column.index(v) for v in column])
        self._same_as = torch.tensor(same, device=self.q.device)

    @property
    def in_keys(self) -> list:
        """What the policy reads: the belief (the joint, or every attribute's marginal) or,
        for ``rule="true_state"``, the true state; and the context. With
        ``tie_break="information"`` also every attribute's marginal."""
        if self.rule == "true_state":
            state = [("state", a) for a in self.model.attributes]
        elif self.joint_key is not None:
            state = [self.joint_key]
        else:
            state = [belief_key(a) for a in self.attributes]
        if self.tie_break == "information":
            state += [belief_key(a) for a in self.model.attributes if belief_key(a) not in state]
        return [*state, CONTEXT_KEY]

    def information(self, td: TensorDictBase) -> torch.Tensor:
        """The information each action's observation is expected to give about the hidden
        state, ``(B, A)`` float64 nats: ``Σ_i I(o_i; f_i')``, the mutual information between
        attribute ``i``'s observation and its value after the step, under the factored
        filter's prediction of each marginal (docs/model.md §3), ``b̂_i = b_i T_i[a, c]``:
        ``H(Σ_f b̂_i(f) Z_i[a, c, f, ·]) − Σ_f b̂_i(f) H(Z_i[a, c, f, ·])``. The attributes'
        readings are taken as independent given the state (the model's factored
        observation), and the marginals as independent (with the exact filter's joint they
        are its marginals). Values below 1e-12 count as 0, so that the rounding of an
        observation that does not depend on the state orders nothing. RockSample: a Check of
        an uncertain rock near the robot gives most, of a rock already known next to none, a
        Move none."""
        c = td.get(CONTEXT_KEY).long().reshape(-1)
        total = None
        for a, (T, Z, H) in self._sensing.items():
            b = td.get(belief_key(a)).to(torch.float64).reshape(c.numel(), -1)
            pred = torch.einsum("bm,abmn->ban", b, T[:, c])           # (B, A, M)
            p_obs = torch.einsum("ban,abno->bao", pred, Z[:, c])      # (B, A, O)
            info = -torch.special.xlogy(p_obs, p_obs).sum(-1) - torch.einsum("ban,abn->ba", pred, H[:, c])
            total = info if total is None else total + info
        return torch.where(total > _NO_INFORMATION, total, 0.0)

    @property
    def policy(self) -> QMDPActor:
        return self._policy

    def state_belief(self, td: TensorDictBase) -> torch.Tensor:
        """``b(n)``, ``(B, N)`` float64: the joint belief, or the product of the marginals on
        each hidden state; renormalized, uniform where it puts no mass on any state.

        Where the hidden states are every combination of the attributes' values, the first
        attribute's changing fastest, the product is formed as an outer product, attribute by
        attribute (about ``2 B N`` multiplies); otherwise by reading each marginal at every
        hidden state (``B N`` per attribute). The two multiply in the same order, so they
        agree bit for bit. At B = 1,000, one thread, beside two other jobs on two cores:
        RockSample(11, 11) 18.8 ms a step against 224 ms, RS(15, 15) 0.66 s against 12.6 s."""
        if self.joint_key is not None:
            b = td.get(self.joint_key).to(torch.float64)
        else:
            marginals = [td.get(belief_key(a)).to(torch.float64) for a in self.attributes]
            if self._outer:
                b = None
                for m in marginals:
                    b = m if b is None else (m.unsqueeze(-1) * b.unsqueeze(-2)).flatten(-2)
            else:
                b = product_of_marginals(marginals, self._product_states)
        total = b.sum(-1, keepdim=True)
        uniform = torch.full_like(b, 1.0 / b.shape[-1])
        return torch.where(total > 0, b / total.clamp_min(1e-300), uniform)

    def state_index(self, td: TensorDictBase) -> torch.Tensor:
        """The hidden state ``n`` ``(B,)`` of the true state ``("state", <attribute>)``."""
        state = td.get("state", None)
        if state is None:
            raise ValueError("rule=true_state needs the true state in the tensordict (an env "
                             "made with return_state=True)")
        values = torch.stack([state.get(a).long().reshape(-1) for a in self.model.attributes], -1)
        code = (values * self._place).sum(-1)
        at = torch.searchsorted(self._codes, code).clamp_max(self._codes.numel() - 1)
        if not bool((self._codes[at] == code).all()):
            raise ValueError("the true state is not one of the model's hidden states")
        return self._order[at]

    def q_values(self, td: TensorDictBase) -> torch.Tensor:
        """``Σ_n b(n) Q(·, c, n)`` (QMDP), ``Q(·, c, argmax b)`` (MLS) or ``Q(·, c, n_true)``,
        ``(B, A)`` float64."""
        c = td.get(CONTEXT_KEY).long().reshape(-1)
        if self.rule == "true_state":
            n = self.state_index(td)
            return self.q[:, c, n].t()
        b = self.state_belief(td).reshape(c.numel(), -1)
        if self.rule == "mls":
            # Q of the most likely hidden state (the first on ties).
            return self.q[:, c, b.argmax(-1)].t()
        return self.belief_average(b, c)

    def belief_average(self, b: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        """``Σ_n b[e, n] Q(·, c[e], n)`` for each env ``e``: ``b`` ``(B, N)``, ``c`` ``(B,)`` ->
        ``(B, A)`` float64.

        The envs are grouped by context, and each group is one ``(B_c, N) · (N, A)`` product
        with its context's slice of ``Q``, read in place: ``B · N · A`` multiply-adds a step,
        whatever the number of contexts ``C``. Forming every context's average in one product
        and keeping the env's own did ``C`` times that: 147 G multiply-adds a step at B = 1,000
        on RockSample(15, 15) (225 cells) against 0.66 G here (0.24 s). Measured at B = 1,000,
        one thread: RS(11,11) 22.8 ms against 247 ms, RS(7,8) 3.9 ms against 10.9 ms, the
        fetch map (8 contexts) 0.83 ms against 0.88 ms; at B = 64 the loop's overhead shows,
        0.44 ms against 0.09 ms on the fetch map.

        Actions with the same ``Q(·, c, ·)`` column get the first one's value, bit for bit
        (see ``_bind_q``)."""
        if b.shape[0] != c.numel():
            raise ValueError(f"belief for {b.shape[0]} envs but {c.numel()} contexts")
        b = b.to(self.q.dtype)
        out = b.new_empty(b.shape[0], self.n_actions)
        # One host sync for the group sizes, not one per context (on a GPU).
        rows_by_context = c.argsort(stable=True).split(torch.bincount(c, minlength=self.n_contexts).tolist())
        for context, rows in enumerate(rows_by_context):
            if rows.numel():
                out[rows] = b.index_select(0, rows) @ self.q[:, context, :].t()
        return out.gather(1, self._same_as[c])

    def state_dict(self) -> dict:
        return {"q": self.q.cpu(), "rng": self.rng.get_state()}

    def load_state_dict(self, state: dict) -> None:
        expected = (self.n_actions, self.n_contexts, self.model.n_states)
        if tuple(state["q"].shape) != expected:
            raise ValueError(f"checkpoint Q has shape {tuple(state['q'].shape)}, expected {expected}")
        self._set_q(state["q"].to(self.device))
        self.rng.set_state(state["rng"])

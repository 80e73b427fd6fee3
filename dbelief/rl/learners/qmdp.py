"""The QMDP planner: the fully observable MDP's Q-values weighted by the belief.

QMDP (Littman, Cassandra & Kaelbling 1995) assumes that all uncertainty disappears after one
step, so it values an action under a belief as the belief-average of the MDP's Q-values. It
needs no training: it shows what each method's beliefs (model §6) are worth to a policy that
knows the map, and it is the demonstrator of the DQN learner (``dbelief.rl.learners.dqn``).
"""

from __future__ import annotations

import functools
from collections.abc import Mapping

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from dbelief.domains.fetch import grid
from dbelief.rl.learners.base import Learner, greedy
from dbelief.domains.fetch.planning import value_iteration
from dbelief.rl.transforms import belief_key

__all__ = ["QMDPPlanner", "QMDPActor", "RULES"]

#: How the planner reads the state: the belief-weighted Q (QMDP), the Q of the belief's most
#: likely cell (MLS), or the Q of the true cell (the fully observable optimum).
RULES = ("qmdp", "mls", "true_state")


@functools.lru_cache(maxsize=8)
def _mdp_q(fetch_map: grid.FetchMap, horizon: int) -> torch.Tensor:
    # Value iteration takes seconds; a map is frozen and hashable (its move_success and collision
    # rule included), so each (map, horizon) is solved once per process (the DQN learner's
    # demonstrator builds a planner too).
    return value_iteration(fetch_map, horizon)


class QMDPActor(TensorDictModuleBase):
    """The planner's policy: the argmax of :meth:`QMDPPlanner.q_values`, ties broken at random
    (the planner's generator). Reads ``belief_x``, ``belief_y``, ``heading``, ``holding``;
    writes ``"action"`` and ``"action_value"`` ``(B, 4)`` float64. A planner has nothing to
    explore for: it acts the same under every exploration type."""

    out_keys = ["action", "action_value"]

    def __init__(self, planner: QMDPPlanner):
        super().__init__()
        cell = ([("state", "x"), ("state", "y")] if planner.rule == "true_state"
                else [belief_key("x"), belief_key("y")])
        self.in_keys = [*cell, "heading", "holding"]
        self.planner = planner

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        q = self.planner.q_values(tensordict)
        return tensordict.update({"action": greedy(q, self.planner.rng), "action_value": q})


class QMDPPlanner(Learner):
    """Each step, the action maximizing ``Σ_cell b(cell) · Q(cell, d, h, a)``.

    ``Q`` is :func:`~dbelief.domains.fetch.planning.value_iteration` on the map of ``env`` (undiscounted,
    horizon ``env.max_steps``, with its ``move_success`` and ``collision_ends_episode``);
    ``b(cell) = b_x(x) · b_y(y)`` renormalized over the free cells (uniform over them where
    the product puts no mass on any); ``d`` and ``h`` are observed exactly (model §2). The
    belief over ``l`` is not used: a cell fixes its area. Ties are broken uniformly at random.

    ``rule="mls"`` is the most-likely-state heuristic instead (Cassandra et al. 1996): the MDP's
    best action in the single most probable cell. QMDP weighs every cell the belief allows, so
    a belief that stays broad (the revision methods mix ``b*`` in at every step) makes any
    Move look like a likely collision, and it turns in place; MLS commits to one cell.

    Args:
        env: the env config (``conf/env/fetch.yaml``; the learner config passes ``${env}``).
        rule: ``"qmdp"`` (belief-weighted Q), ``"mls"`` (Q of the most likely cell) or
            ``"true_state"`` (Q of the true cell: the fully observable optimal policy, which reads
            ``("state", "x" | "y")`` and so needs an env made with ``return_state=True``).
        sizes: number of values of each attribute (must match the map's ``x`` and ``y``).
        n_actions: size of the action space (4).
        total_episodes, seed, device: as for every learner (the seed drives tie-breaking).

    Examples:
        >>> from omegaconf import OmegaConf
        >>> from dbelief.runtime.paths import CONF_DIR
        >>> env = OmegaConf.to_container(OmegaConf.load(CONF_DIR / "env" / "fetch.yaml"))
        >>> planner = QMDPPlanner(env, sizes={"x": 13, "y": 13, "l": 4})
        >>> planner.q.shape
        torch.Size([13, 13, 4, 2, 4])
    """

    name = "qmdp"

    def __init__(
        self,
        env: Mapping,
        sizes: Mapping[str, int] | None = None,
        n_actions: int = 4,
        total_episodes: int = 0,
        seed: int = 0,
        device=None,
        rule: str = "qmdp",
    ):
        if rule not in RULES:
            raise ValueError(f"rule must be one of {RULES}, got {rule!r}")
        self.rule = rule
        fetch_map = grid.fetch_map(env)
        H, W = fetch_map.shape
        if sizes is not None and (sizes.get("x"), sizes.get("y")) != (H, W):
            raise ValueError(f"sizes {dict(sizes)} do not match the map's {H}x{W} grid")
        if n_actions != 4:
            raise ValueError(f"n_actions must be 4 for the fetch task, got {n_actions!r}")
        horizon = env.get("max_steps", 200)
        self.device = torch.device(device or "cpu")
        q = _mdp_q(fetch_map, int(horizon))  # with the map's move_success and collision rule
        self.q = q.to(self.device, copy=True)
        free = fetch_map.tensors()["free"].to(self.device)
        self.free = free.to(torch.float64)
        # Q as a (cells, (d, h, a)) matrix, so one matmul gives every (d, h)'s belief average.
        self._q_cells = self.q.reshape(H * W, -1)
        self.rng = torch.Generator(device=self.device)
        self.rng.manual_seed(int(seed))
        self._policy = QMDPActor(self)

    @property
    def policy(self) -> QMDPActor:
        return self._policy

    def cell_belief(self, td: TensorDictBase) -> torch.Tensor:
        """``b(cell)``, ``(B, H, W)`` float64: the product of the x and y beliefs on free cells."""
        bx = td.get(belief_key("x")).to(torch.float64)
        by = td.get(belief_key("y")).to(torch.float64)
        b = bx.unsqueeze(-1) * by.unsqueeze(-2) * self.free
        total = b.sum((-1, -2), keepdim=True)
        uniform = self.free / self.free.sum()
        return torch.where(total > 0, b / total.clamp_min(1e-300), uniform)

    def q_values(self, td: TensorDictBase) -> torch.Tensor:
        """``Σ_cell b(cell) Q(cell, d, h, ·)`` (QMDP) or ``Q(argmax b, d, h, ·)`` (MLS),
        ``(B, 4)`` float64."""
        if self.rule == "true_state":
            state = td.get("state", None)
            if state is None:
                raise ValueError("rule=true_state needs the true state in the tensordict (an env "
                                 "made with return_state=True)")
            x, y = (state.get(a).long().reshape(-1) for a in ("x", "y"))
            d = td.get("heading").long().reshape(-1)
            h = td.get("holding").long().reshape(-1)
            return self.q[x, y, d, h]
        b = self.cell_belief(td).flatten(-2)
        if self.rule == "mls":
            # One-hot on the most likely cell (the first on ties).
            b = torch.zeros_like(b).scatter_(-1, b.argmax(-1, keepdim=True), 1.0)
        q_all = (b @ self._q_cells).view(-1, 4, 2, 4)  # (B, d, h, a)
        d = td.get("heading").long().reshape(-1)
        h = td.get("holding").long().reshape(-1)
        return q_all[torch.arange(d.numel(), device=d.device), d, h]

    def state_dict(self) -> dict:
        return {"q": self.q.cpu(), "rng": self.rng.get_state()}

    def load_state_dict(self, state: dict) -> None:
        if tuple(state["q"].shape) != tuple(self.q.shape):
            raise ValueError(f"checkpoint Q has shape {tuple(state['q'].shape)}, expected {tuple(self.q.shape)}")
        self.q = state["q"].to(self.device)
        self._q_cells = self.q.reshape(self.q.shape[0] * self.q.shape[1], -1)
        self.rng.set_state(state["rng"])

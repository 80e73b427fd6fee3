"""The fetch MDP as one table over ``(x, y, d, h, a)`` (model §1): the rules, written once.

Every consumer reads :class:`FetchMDP` instead of re-stating the rules: the batched env's step
(a gather), the exact filter, the factored transition tensors of model §3, the projected filter
of model §3b, value iteration and shortest paths, and the numpy baseline. Build it with
:meth:`dbelief.domains.fetch.grid.FetchMap.mdp`; this module imports torch alone.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import torch

__all__ = [
    "FetchMDP", "ACTIONS", "HEADINGS", "TURN_LEFT", "TURN_RIGHT", "MOVE", "GRAB",
    "REWARD_STEP", "REWARD_COLLISION", "REWARD_GRAB", "REWARD_GOAL",
]

#: Action indices (model §1).
ACTIONS = ("turn_left", "turn_right", "move", "grab")
TURN_LEFT, TURN_RIGHT, MOVE, GRAB = range(4)
#: Headings: 0 North, 1 East, 2 South, 3 West; North is x - 1, East y + 1.
HEADINGS = ("north", "east", "south", "west")
DX = (-1, 0, 1, 0)
DY = (0, 1, 0, -1)

#: The rewards of model §1; a step gets exactly one of them.
REWARD_STEP = -1.0
REWARD_COLLISION = -10.0
REWARD_GRAB = 20.0
REWARD_GOAL = 100.0


@dataclass(frozen=True, eq=False)
class FetchMDP:
    """The fully observable fetch MDP over the grid's cells (model §1), as lookup tables.

    Every ``(x, y, d, h, a)`` table has shape ``(H, W, 4, 2, 4)`` and is indexed
    ``[x, y, d, h, a]`` (``h`` as 0/1; a bool tensor must be ``.long()``-ed first). An action
    has two outcomes: with probability ``p_success`` the table's successor ``next_*``, with
    reward ``reward``, ``terminated`` and ``goal``; otherwise (only a Move that would succeed,
    when ``move_success < 1``) the robot stays where it is with :data:`REWARD_STEP`, not
    terminated. Wall cells are not states: every action there is a self-loop with
    :data:`REWARD_STEP` and nothing blocks, collides or ends.

    Attributes:
        next_x, next_y, next_d: ``(H, W, 4, 2, 4)`` int64, the successor's row, column, heading.
        next_h: ``(H, W, 4, 2, 4)`` bool, the successor's holding flag (a Grab of the object).
        reward: ``(H, W, 4, 2, 4)`` float64, the successor's reward (:data:`REWARD_STEP`,
            :data:`REWARD_COLLISION`, :data:`REWARD_GRAB` or :data:`REWARD_GOAL`).
        collides: ``(H, W, 4, 2, 4)`` bool, a Move into a blocked front cell (the robot stays;
            -10), under either collision rule.
        goal: ``(H, W, 4, 2, 4)`` bool, a Move onto the target while holding (+100; a success).
        terminated: ``(H, W, 4, 2, 4)`` bool, ``goal | (collides & collision_ends_episode)``.
        p_success: ``(H, W, 4, 2, 4)`` float64, ``move_success`` where ``a`` is a Move that
            is not blocked (from a free cell), 1 everywhere else.
        front_x, front_y: ``(H, W, 4)`` int64, the cell in front for heading ``d``; it may lie
            off the grid (-1 or H / W), see ``on_grid``.
        on_grid: ``(H, W, 4)`` bool, the front cell lies on the grid.
        front_cell: ``(H, W, 4)`` int64, the front cell's flat index ``fx * W + fy``, or the cell's
            own index where the front is off the grid (so it can always be gathered).
        object_blocks: ``(H, W, 4, 2)`` bool, the front cell is the object's and ``h`` is false.
        open: ``(H, W, 4, 2)`` bool, a Move is allowed by model §1: the front cell is on the grid,
            free, and not ``object_blocks``; False on walls.
        move_success, collision_ends_episode: the two options of model §1 the tables were built
            with.

    Flat indices: a cell is ``c = x * W + y`` and a state ``((c * 4 + d) * 2 + h)``
    (:meth:`state_index`), so ``table.reshape(-1)[state * 4 + a]`` gathers any table above
    for a batch of states and actions.

    For filters on a joint over cells (the exact filter; the projected filter of model §3b,
    step 2), :meth:`cell_dynamics` gives, for every ``(d, h, a)`` and cell, where a cell's mass
    goes and with what probability: ``dest, p = mdp.cell_dynamics()``, both
    ``(4, 2, 4, H * W)`` indexed ``[d, h, a, c]``; for a batch with ``q`` ``(B, H * W)`` and
    ``d, h, a`` ``(B,)``::

        q_next = torch.zeros_like(q).scatter_add(-1, dest[d, h, a], p[d, h, a] * q) + (1 - p[d, h, a]) * q

    The front cell and the Move rule on their own: ``front_cell[x, y, d]`` (``(H, W, 4)``,
    flat), ``open[x, y, d, h]`` (``(H, W, 4, 2)``: a Move there is allowed), the float
    ``move_success``; ``dest`` is ``front_cell`` exactly where ``a`` is a Move and ``open``,
    and ``c`` otherwise. With a learned knowledge ``K`` instead of the map (model §3b), a Move
    from ``c`` goes to ``front_cell`` with probability ``move_success * K_free(front)`` where
    ``on_grid & ~object_blocks`` (``(H, W, 4)`` and ``(H, W, 4, 2)``), and stays otherwise.

    Examples:
        >>> from dbelief.domains.fetch.grid import FetchMap
        >>> mdp = FetchMap(map=["1#2", "hhh"], areas="12h", hall="h", target=[0, 0],
        ...                object=[0, 2]).mdp()
        >>> mdp.shape, tuple(mdp.reward.shape)
        ((2, 3), (2, 3, 4, 2, 4))
        >>> int(mdp.next_x[1, 0, 0, 0, MOVE]), mdp.reward[1, 0, 3, 0, MOVE].item()  # North; West
        (0, -10.0)
    """

    next_x: torch.Tensor
    next_y: torch.Tensor
    next_d: torch.Tensor
    next_h: torch.Tensor
    reward: torch.Tensor
    collides: torch.Tensor
    goal: torch.Tensor
    terminated: torch.Tensor
    p_success: torch.Tensor
    front_x: torch.Tensor
    front_y: torch.Tensor
    on_grid: torch.Tensor
    front_cell: torch.Tensor
    object_blocks: torch.Tensor
    open: torch.Tensor
    move_success: float
    collision_ends_episode: bool

    @classmethod
    def build(
        cls,
        free: torch.Tensor,
        target: tuple[int, int],
        object: tuple[int, int],
        move_success: float = 1.0,
        collision_ends_episode: bool = True,
    ) -> FetchMDP:
        """The tables of model §1 for a grid whose free cells are ``free`` (``(H, W)`` bool),
        with the target and object cells ``(x, y)``."""
        H, W = free.shape
        x = torch.arange(H).view(H, 1, 1, 1, 1)
        y = torch.arange(W).view(1, W, 1, 1, 1)
        d = torch.arange(4).view(1, 1, 4, 1, 1)
        h = torch.tensor([False, True]).view(1, 1, 1, 2, 1)
        a = torch.arange(4).view(1, 1, 1, 1, 4)
        fx = x + torch.tensor(DX)[d]
        fy = y + torch.tensor(DY)[d]
        on_grid = (fx >= 0) & (fx < H) & (fy >= 0) & (fy < W)
        front_free = on_grid & free[fx.clamp(0, H - 1), fy.clamp(0, W - 1)]
        object_blocks = (fx == object[0]) & (fy == object[1]) & ~h
        here = free[x, y]
        open_ = here & front_free & ~object_blocks
        moves = (a == MOVE) & open_
        collides = here & (a == MOVE) & ~open_
        grabs = here & (a == GRAB) & object_blocks
        goal = moves & h & (fx == target[0]) & (fy == target[1])
        turn = torch.where(a == TURN_LEFT, (d + 3) % 4, torch.where(a == TURN_RIGHT, (d + 1) % 4, d))
        shape = (H, W, 4, 2, 4)
        one = torch.ones((), dtype=torch.float64)  # a Python scalar in where() would be float32
        full = lambda t: t.expand(shape).contiguous()  # noqa: E731
        reward = torch.full(shape, REWARD_STEP, dtype=torch.float64)
        reward[full(collides)] = REWARD_COLLISION
        reward[full(grabs)] = REWARD_GRAB
        reward[full(goal)] = REWARD_GOAL
        return cls(
            next_x=full(torch.where(moves, fx, x)),
            next_y=full(torch.where(moves, fy, y)),
            next_d=full(torch.where(here, turn, d)),
            next_h=full(h | grabs),
            reward=reward,
            collides=full(collides),
            goal=full(goal),
            terminated=full(goal | (collides & bool(collision_ends_episode))),
            p_success=full(torch.where(moves, one * float(move_success), one)),
            front_x=fx.view(H, 1, 4).expand(H, W, 4).contiguous(),
            front_y=fy.view(1, W, 4).expand(H, W, 4).contiguous(),
            on_grid=on_grid.view(H, W, 4),
            front_cell=torch.where(on_grid, fx * W + fy, x * W + y).view(H, W, 4),
            object_blocks=object_blocks.view(H, W, 4, 2),
            open=open_.view(H, W, 4, 2),
            move_success=float(move_success),
            collision_ends_episode=bool(collision_ends_episode),
        )

    # ------------------------------------------------------------------ derived views
    @property
    def shape(self) -> tuple[int, int]:
        """The grid's ``(H, W)``."""
        return tuple(self.open.shape[:2])

    @property
    def next_cell(self) -> torch.Tensor:
        """``(H, W, 4, 2, 4)`` int64: the successor's flat cell index ``x * W + y``."""
        return self.next_x * self.shape[1] + self.next_y

    @property
    def next_state(self) -> torch.Tensor:
        """``(H, W, 4, 2, 4)`` int64: the successor's flat state index (:meth:`state_index`)."""
        return self.state_index(self.next_x, self.next_y, self.next_d, self.next_h)

    def cell_dynamics(self) -> tuple[torch.Tensor, torch.Tensor]:
        """``(dest, p)``, int64 and float64, both ``(4, 2, 4, H * W)`` indexed ``[d, h, a, c]``:
        with probability ``p`` the mass on flat cell ``c`` moves to ``dest``, else it stays on
        ``c`` (model §1; see the class docstring for a batched step)."""
        H, W = self.shape
        flat = lambda t: t.permute(2, 3, 4, 0, 1).reshape(4, 2, 4, H * W)  # noqa: E731
        return flat(self.next_cell), flat(self.p_success)

    def state_index(self, x, y, d, h) -> torch.Tensor:
        """The flat index ``((x * W + y) * 4 + d) * 2 + h`` of ``(x, y, d, h)`` into the
        ``H * W * 4 * 2`` states, so that ``table.reshape(-1)[state_index(...) * 4 + a]``
        reads one ``(x, y, d, h, a)`` entry of every table above."""
        return ((x * self.shape[1] + y) * 4 + d) * 2 + torch.as_tensor(h).long()

    def to(self, device) -> FetchMDP:
        """A copy with every table on ``device``."""
        return FetchMDP(**{
            f.name: (v.to(device) if isinstance(v := getattr(self, f.name), torch.Tensor) else v)
            for f in fields(self)
        })

"""The fetch domain's map and every tensor derived from it (model §1-4).

One :class:`FetchMap` is built from the config's ASCII map (:func:`fetch_map` reads it from the
env config); the MDP's tables (:meth:`FetchMap.mdp`, model §1), the observation model (Eq. 8),
the factored transition tensors (model §3) and the map's domain knowledge (model §4) are all read
off it, so nothing about the map or the rules is written twice; :func:`fetch_model` reads the
map and its MDP as a :class:`~dbelief.core.model.FactoredPOMDP` (below).
"""

from __future__ import annotations

import random
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, fields

import torch

from dbelief.core.model import FactoredPOMDP
from dbelief.domains.fetch.mdp import (  # noqa: F401  (the action names are re-exported)
    ACTIONS, DX, DY, GRAB, HEADINGS, MOVE, REWARD_STEP, TURN_LEFT, TURN_RIGHT, FetchMDP,
)

__all__ = ["FetchMap", "fetch_map", "fetch_model", "start_distribution", "generate_map",
           "read_map_file", "map_rows",
           "default_max_steps", "ACTIONS", "HEADINGS", "ATTRIBUTES", "ROOM_AREAS"]

#: The partially observable attributes, in the order used everywhere.
ATTRIBUTES = ("x", "y", "l")

WALL = "#"


def _as_cell(name: str, value) -> tuple[int, int]:
    try:
        x, y = (int(v) for v in value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a cell [x, y], got {value!r}") from None
    return x, y


@dataclass(frozen=True)
class FetchMap:
    """A parsed fetch map with its derived tensors.

    Args:
        map: the grid as a list of equal-length row strings. ``#`` is a wall; every other
            character must be one of ``areas`` and names the cell's area (model §1).
        areas: the area characters in index order (default ``"1c2h"``: room1, corridor, room2,
            hall, so ``l`` = 0..3).
        hall: the area character of the cells that the default ``start='hall'`` draws from.
        target: the target cell ``[x, y]`` (red in the paper).
        object: the object's cell ``[x, y]`` (blue in the paper).
        p: probability of observing the true value (Eq. 8), in (0, 1].
        obs_radius: half-width of the observation window (Eq. 8 uses 2).
        move_success: probability that a Move which would succeed does move (model §1).
        collision_ends_episode: whether a collision terminates the episode (model §1).

    Raises:
        ValueError: on a malformed map (unknown character, rows of unequal length, no free hall
            cell, target or object on a wall, outside the grid, or the object unreachable
            from the hall or the target unreachable from the object), ``p``/``move_success``
            outside (0, 1], or ``collision_ends_episode`` not a bool.

    Examples:
        >>> m = FetchMap(map=["1#2", "hhh"], areas="12h", hall="h", target=[0, 0], object=[0, 2])
        >>> m.n_free, m.sizes
        (5, (2, 3, 3))
    """

    map: Sequence[str]
    areas: str = "1c2h"
    hall: str = "h"
    target: Sequence[int] = (0, 0)
    object: Sequence[int] = (0, 12)
    p: float = 0.3
    obs_radius: int = 2
    move_success: float = 1.0
    collision_ends_episode: bool = True
    _derived: dict = field(default_factory=dict, init=False, repr=False, compare=False)

    def __post_init__(self):
        rows = list(self.map) if not isinstance(self.map, str) else None
        if rows is None or not rows or not all(isinstance(r, str) for r in rows):
            raise ValueError(f"map must be a non-empty list of row strings, got {self.map!r}")
        widths = {len(r) for r in rows}
        if len(widths) != 1 or 0 in widths:
            raise ValueError(
                "map rows must all have the same non-zero length, got lengths "
                f"{[len(r) for r in rows]}"
            )
        areas = str(self.areas)
        if len(set(areas)) != len(areas) or WALL in areas or not areas:
            raise ValueError(f"areas must be distinct non-'#' characters, got {self.areas!r}")
        if str(self.hall) not in areas:
            raise ValueError(f"hall must be one of areas {areas!r}, got {self.hall!r}")
        for i, row in enumerate(rows):
            bad = sorted(set(row) - set(areas) - {WALL})
            if bad:
                raise ValueError(
                    f"map row {i} ({row!r}) has unknown character(s) {bad}; "
                    f"allowed: '#' and the areas {areas!r}"
                )
        for name, value in (("p", self.p), ("move_success", self.move_success)):
            if not (isinstance(value, (int, float)) and 0.0 < float(value) <= 1.0):
                raise ValueError(f"{name} must be in (0, 1], got {value!r}")
        if not isinstance(self.collision_ends_episode, bool):
            raise ValueError(
                f"collision_ends_episode must be true or false, got {self.collision_ends_episode!r}"
            )
        if not (isinstance(self.obs_radius, int) and self.obs_radius >= 0):
            raise ValueError(f"obs_radius must be an integer >= 0, got {self.obs_radius!r}")
        object.__setattr__(self, "map", tuple(rows))
        object.__setattr__(self, "areas", areas)
        H, W = self.shape
        for name in ("target", "object"):
            x, y = _as_cell(name, getattr(self, name))
            if not (0 <= x < H and 0 <= y < W):
                raise ValueError(f"{name} {[x, y]} lies outside the {H}x{W} map")
            if rows[x][y] == WALL:
                raise ValueError(f"{name} {[x, y]} lies on a wall")
            object.__setattr__(self, name, (x, y))
        if self.target == self.object:
            raise ValueError(f"target and object must be different cells, both are {self.target}")
        if not self.hall_cells:
            raise ValueError(f"map has no free hall cell (no {self.hall!r} character)")
        reach = self._reachable(self.hall_cells, holding=False)
        if self.object not in {c for c in reach} and not self._adjacent_to(self.object, reach):
            raise ValueError(f"object {list(self.object)} is unreachable from the hall")
        reach_h = self._reachable([self.object], holding=True)
        if self.target not in reach_h:
            raise ValueError(f"target {list(self.target)} is unreachable from the object")

    # ------------------------------------------------------------------ geometry
    @property
    def shape(self) -> tuple[int, int]:
        return len(self.map), len(self.map[0])

    @property
    def sizes(self) -> tuple[int, int, int]:
        """Number of values of ``x``, ``y`` and ``l``: ``(M_x, M_y, M_l)``."""
        H, W = self.shape
        return H, W, len(self.areas)

    def is_free(self, x: int, y: int) -> bool:
        H, W = self.shape
        return 0 <= x < H and 0 <= y < W and self.map[x][y] != WALL

    @property
    def free_cells(self) -> list[tuple[int, int]]:
        H, W = self.shape
        return [(x, y) for x in range(H) for y in range(W) if self.map[x][y] != WALL]

    @property
    def n_free(self) -> int:
        return len(self.free_cells)

    @property
    def hall_cells(self) -> list[tuple[int, int]]:
        return [(x, y) for x, y in self.free_cells if self.map[x][y] == self.hall]

    def area_of(self, x: int, y: int) -> int:
        return self.areas.index(self.map[x][y])

    def _reachable(self, sources, holding: bool) -> set[tuple[int, int]]:
        mdp = self.mdp()
        h = int(holding)
        open_ = mdp.open[..., h].tolist()
        front = torch.stack([mdp.front_x, mdp.front_y], -1).tolist()
        seen, frontier = set(sources), list(sources)
        while frontier:
            x, y = frontier.pop()
            for d in range(4):
                if open_[x][y][d]:
                    nxt = tuple(front[x][y][d])
                    if nxt not in seen:
                        seen.add(nxt)
                        frontier.append(nxt)
        return seen

    def _adjacent_to(self, cell, cells) -> bool:
        return any((cell[0] - DX[d], cell[1] - DY[d]) in cells for d in range(4))

    # ------------------------------------------------------------------ derived tensors
    def _cached(self, name, fn):
        if name not in self._derived:
            self._derived[name] = fn()
        return self._derived[name]

    def mdp(self) -> FetchMDP:
        """The fetch MDP's tables over ``(x, y, d, h, a)`` for this map, its ``move_success``
        and ``collision_ends_episode`` (model §1; see :class:`~dbelief.domains.fetch.mdp.FetchMDP`).
        Built once per map and shared: do not modify the tensors."""

        def build():
            free = torch.tensor([[c != WALL for c in row] for row in self.map])
            return FetchMDP.build(
                free, self.target, self.object, self.move_success, self.collision_ends_episode
            )

        return self._cached("mdp", build)

    def model(self, start="hall"):
        """The map as a :class:`~dbelief.core.model.FactoredPOMDP`
        (:func:`fetch_model`), built once per ``start``."""
        key = start if isinstance(start, str) else tuple(int(v) for v in start)
        return self._cached(f"model_{key}", lambda: fetch_model(self, start))

    def tensors(self) -> dict[str, torch.Tensor]:
        """Lookup tables of the map (int64 / bool, CPU); the dynamics are in :meth:`mdp`.

        ``area`` (H, W) with -1 on walls; ``free`` (H, W) bool; ``hall_cells`` and
        ``start_cells`` (N, 2) int64 (the latter: every free cell but the object's, for
        ``start='any'``).
        """

        def build():
            H, W = self.shape
            area = torch.full((H, W), -1, dtype=torch.long)
            for x, y in self.free_cells:
                area[x, y] = self.area_of(x, y)
            others = [c for c in self.free_cells if c != self.object]
            return {
                "area": area,
                "free": area >= 0,
                "hall_cells": torch.tensor(self.hall_cells, dtype=torch.long),
                "start_cells": torch.tensor(others, dtype=torch.long),
            }

        return self._cached("tensors", build)

    def observation_matrix(self, attribute: str) -> torch.Tensor:
        """``Z[f, o] = P(o | f)`` for one attribute, Eq. 8 (model §2), float64 ``(M, M)``.

        The window is ``[f - R, f + R]`` clipped to the attribute's range, with ``K`` its size:
        ``P(o = f) = p`` and ``(1 - p) / (K - 1)`` for the other values in the window. Where
        ``K = 1`` the observation is exact.
        """
        M = self.sizes[ATTRIBUTES.index(attribute)]

        def build():
            Z = torch.zeros(M, M, dtype=torch.float64)
            R = self.obs_radius
            for f in range(M):
                window = list(range(max(0, f - R), min(M - 1, f + R) + 1))
                K = len(window)
                if K == 1:
                    Z[f, f] = 1.0
                    continue
                Z[f, window] = (1.0 - self.p) / (K - 1)
                Z[f, f] = self.p
            return Z

        return self._cached(f"Z_{attribute}", build)

    def _cell_values(self, x: int, y: int) -> tuple[int, int, int]:
        return x, y, self.area_of(x, y)

    def transition_tensor(self, attribute: str) -> torch.Tensor:
        """Factored transition ``T[a, d, h, f, f'] = P(f' | f, a, d, h)`` (model §3), float64.

        Each free cell's two outcomes in :meth:`mdp` (its successor with ``p_success``, staying
        with ``1 - p_success``) are averaged over the free cells with value ``f``, the other
        attributes being uniform over them; a value that no free cell has gets an identity
        row. Shape ``(4 actions, 4 headings, 2 holding, M, M)``.
        """
        k = ATTRIBUTES.index(attribute)
        M = self.sizes[k]

        def build():
            mdp = self.mdp()
            nx, ny, p = mdp.next_x.tolist(), mdp.next_y.tolist(), mdp.p_success.tolist()
            # Accumulated in Python floats, cell by cell as the env visits them, so that the
            # sums (hence every filter step downstream) round the same on every build.
            acc = [[[[[0.0] * M for _ in range(M)] for _ in range(2)] for _ in range(4)] for _ in range(4)]
            counts = torch.zeros(M, dtype=torch.float64)
            for x, y in self.free_cells:
                f = self._cell_values(x, y)[k]
                counts[f] += 1
                for d in range(4):
                    for h in (0, 1):
                        for a in range(4):
                            q = p[x][y][d][h][a]
                            g = self._cell_values(nx[x][y][d][h][a], ny[x][y][d][h][a])[k]
                            acc[a][d][h][f][g] += q
                            acc[a][d][h][f][f] += 1.0 - q
            T = torch.tensor(acc, dtype=torch.float64)
            seen = counts > 0
            T[..., seen, :] /= counts[seen, None]
            T[..., ~seen, :] = torch.eye(M, dtype=torch.float64)[~seen]
            return T

        return self._cached(f"T_{attribute}", build)

    def joint_counts(self, a: str, b: str) -> torch.Tensor:
        """Number of free cells with attribute ``a`` = i and ``b`` = j, float64 ``(M_a, M_b)``."""
        ka, kb = ATTRIBUTES.index(a), ATTRIBUTES.index(b)
        N = torch.zeros(self.sizes[ka], self.sizes[kb], dtype=torch.float64)
        for x, y in self.free_cells:
            v = self._cell_values(x, y)
            N[v[ka], v[kb]] += 1
        return N

    def conditional(self, given: str, of: str) -> torch.Tensor:
        """The map's knowledge ``P[i, j] = P(of = j | given = i)`` (model §4), float64.

        From a uniform draw over the free cells; a row whose conditioning value never occurs
        is uniform.
        """

        def build():
            N = self.joint_counts(given, of)
            rows = N.sum(-1, keepdim=True)
            return torch.where(rows > 0, N / rows.clamp_min(1), torch.full_like(N, 1 / N.shape[-1]))

        return self._cached(f"P_{of}|{given}", build)

    def marginal(self, attribute: str) -> torch.Tensor:
        """The free-cell marginal of one attribute, float64 ``(M,)``."""
        other = "y" if attribute != "y" else "x"
        N = self.joint_counts(attribute, other).sum(-1)
        return N / N.sum()

    def cell_index(self) -> torch.Tensor:
        """``(H, W)`` int64: the index of each free cell in :attr:`free_cells`, -1 on walls."""

        def build():
            H, W = self.shape
            idx = torch.full((H, W), -1, dtype=torch.long)
            for i, (x, y) in enumerate(self.free_cells):
                idx[x, y] = i
            return idx

        return self._cached("cell_index", build)


_MAP_FIELDS = tuple(f.name for f in fields(FetchMap) if f.init)


# ------------------------------------------------------------------ generated maps
# docs/model.md, "Generated maps" (env=generated env.size=N env.rooms=R env.map_seed=S). The
# layout, top to bottom: one band of R rectangular rooms side by side, 1-cell walls between them;
# a wall row with one door per room (a corridor cell, area c) at a column drawn from map_seed;
# the hall (area h) below, where episodes start. The rooms' widths differ by at most one cell
# (their order drawn from map_seed), so their sizes differ by a factor of at most 1.5. The
# target is the top-left corner of the leftmost room and the object the top-right corner of the
# rightmost one, the two corners furthest apart in different rooms. Areas are numbered rooms
# first (left to right), then c, then h, so neighbouring area numbers are neighbouring rooms.
# The draws use Python's own Mersenne Twister (random.Random, seeded by a string), so the same
# size, rooms and map_seed give the same map on any machine and torch build.

#: The area characters of rooms 0..15 (``c`` and ``h`` are the corridor and the hall).
ROOM_AREAS = "0123456789abdefg"

#: The smallest grid.
MIN_SIZE = 9


def _check_int(name: str, value, low: int, high: int | None = None) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < low or (high is not None and value > high):
        bound = f">= {low}" if high is None else f"in [{low}, {high}]"
        raise ValueError(f"env.{name} must be an integer {bound}, got {value!r}")
    return value


def min_size(rooms: int) -> int:
    """The smallest ``N`` that holds ``rooms`` rooms of width >= 2 with walls between them."""
    return max(MIN_SIZE, 3 * rooms - 1)


def default_max_steps(size: int) -> int:
    """``max(200, 8 N)``: the episode limit of a generated map unless ``max_steps`` is set."""
    return max(200, 8 * size)


def generate_map(size: int, rooms: int, map_seed: int = 0) -> dict:
    """The map keys of a generated fetch map (the layout above; docs/model.md, "Generated maps"): ``map`` (``N`` row strings),
    ``areas``, ``hall``, ``target`` and ``object``, as :class:`~dbelief.domains.fetch.grid.FetchMap`
    takes them.

    Raises:
        ValueError: naming ``env.size``, ``env.rooms`` or ``env.map_seed`` where one is not an
            integer in range, or where ``size`` is too small for ``rooms`` rooms.

    Examples:
        >>> m = generate_map(9, 2, map_seed=0)
        >>> print("\\n".join(m["map"]))
        0000#1111
        0000#1111
        0000#1111
        0000#1111
        c#####c##
        hhhhhhhhh
        hhhhhhhhh
        hhhhhhhhh
        hhhhhhhhh
        >>> m["areas"], m["target"], m["object"]
        ('01ch', [0, 0], [0, 8])
    """
    _check_int("size", size, MIN_SIZE)
    _check_int("rooms", rooms, 2, len(ROOM_AREAS))
    _check_int("map_seed", map_seed, 0)
    if size < min_size(rooms):
        raise ValueError(f"env.size={size} is too small for env.rooms={rooms}: {rooms} rooms side by "
                         f"side, each at least 2 cells wide with walls between, need env.size >= {min_size(rooms)}")
    rng = random.Random(f"dbelief-generated-{size}-{rooms}-{map_seed}")
    inner = size - (rooms - 1)  # the columns that rooms fill, walls between them taken out
    widths = [inner // rooms + 1] * (inner % rooms) + [inner // rooms] * (rooms - inner % rooms)
    rng.shuffle(widths)
    height = max(2, round(0.4 * size))  # the default map's 5 rows of 13
    row = []
    doors = []
    col = 0
    for i, w in enumerate(widths):
        row.extend(ROOM_AREAS[i] * w)
        doors.append(col + rng.randrange(w))
        col += w
        if i < rooms - 1:
            row.append(WALL)
            col += 1
    wall = [WALL] * size
    for d in doors:
        wall[d] = "c"
    grid = ["".join(row)] * height + ["".join(wall)] + ["h" * size] * (size - height - 1)
    return {"map": grid, "areas": ROOM_AREAS[:rooms] + "ch", "hall": "h",
            "target": [0, 0], "object": [0, size - 1]}


def read_map_file(path) -> list[str]:
    """The rows of a map file (``env.map_file``): one row a line, as in ``conf/env/fetch.yaml``'s
    ``map``; blank lines and comments are skipped. A comment is a line that starts with ``#``
    and a space, or is ``#`` alone: map rows hold no spaces, and a row may start with a wall
    (``######c######``), so ``#`` then a map character is a row.

    Raises:
        ValueError: naming ``env.map_file`` where the file does not exist, is not text or
            holds no row.
    """
    from pathlib import Path

    p = Path(str(path)).expanduser()
    if not p.is_file():
        raise ValueError(f"env.map_file: no file at {str(path)!r}")
    try:
        lines = p.read_text().splitlines()
    except (OSError, UnicodeDecodeError) as e:
        raise ValueError(f"env.map_file: {str(path)!r} is not a readable text file ({type(e).__name__})") from None
    rows = [line.strip() for line in lines]
    rows = [r for r in rows if r and r != WALL and not r.startswith(WALL + " ") and not r.startswith(WALL + "\t")]
    if not rows:
        raise ValueError(f"env.map_file: {str(path)!r} holds no map rows")
    return rows


def map_rows(map, map_file=None) -> list[str]:
    """The map's rows: those of ``map_file`` (:func:`read_map_file`) where it is set, else
    ``map``, which must be a list of rows.

    Raises:
        ValueError: naming ``env.map`` where it is a string (a path, or one row): it takes a
            list of rows, or use ``env.map_file``.
    """
    if map_file is not None:
        return read_map_file(map_file)
    if isinstance(map, str):
        raise ValueError(f"env.map takes a list of rows such as ['11#22', 'hhhhh'], got the string "
                         f"{map!r}; for a map in a text file use env.map_file=PATH")
    return list(map)


def fetch_map(env: Mapping) -> FetchMap:
    """The :class:`FetchMap` of an env config (``conf/env/fetch.yaml``, as a config node or any
    mapping; ``conf/env/generated.yaml``'s ``size``, ``rooms``, ``map_seed`` make the map with
    :func:`generate_map`): its map keys (``map``, ``areas``, ..., ``move_success``,
    ``collision_ends_episode``); the env's other keys (``max_steps``, ``start``) are ignored.
    The same map as ``FetchEnv(**env).map``.

    Raises:
        ValueError: if ``env`` is not a mapping with a ``map`` key, or the map is malformed.

    Examples:
        >>> fetch_map({"map": ["1#2", "hhh"], "areas": "12h", "target": [0, 0],
        ...            "object": [0, 2], "max_steps": 50}).n_free
        5
    """
    if isinstance(env, Mapping) and "map" not in env and "size" in env:
        layout = generate_map(env["size"], env.get("rooms", 4), env.get("map_seed", 0))
        env = {**{k: env[k] for k in env if k not in ("size", "rooms", "map_seed")}, **layout}
    if isinstance(env, Mapping) and "map" not in env and env.get("map_file") is not None:
        env = {**env, "map": None}
    if not isinstance(env, Mapping) or "map" not in env:
        raise ValueError(f"env must be the env config (a mapping with a 'map' key, or size, rooms "
                         f"and map_seed for a generated map), got {env!r}")
    kw = {k: env[k] for k in _MAP_FIELDS if k in env}
    kw["map"] = map_rows(env["map"], env.get("map_file"))
    # Config nodes give ListConfig rows and cells; FetchMap wants plain sequences.
    for k in ("map", "target", "object"):
        if k in kw and not isinstance(kw[k], str):
            kw[k] = list(kw[k])
    return FetchMap(**kw)


def start_distribution(fetch_map: FetchMap, start="hall") -> torch.Tensor:
    """``(N, 8)`` float64: the start distribution over (free cell, ``d * 2 + h``) of the env's
    ``start`` option (docs/model.md §1): ``"hall"`` or ``"any"`` (uniform cell and heading, not
    holding) or ``[x, y, d]``."""
    index = fetch_map.cell_index()
    tables = fetch_map.tensors()
    N = fetch_map.n_free
    dist = torch.zeros(N, 8, dtype=torch.float64)
    if isinstance(start, str):
        if start not in ("hall", "any"):
            raise ValueError(f"start must be 'hall', 'any' or [x, y, d], got {start!r}")
        cells = tables["hall_cells"] if start == "hall" else tables["start_cells"]
        n = index[cells[:, 0], cells[:, 1]]
        dist[n.unsqueeze(-1), torch.arange(0, 8, 2)] = 1.0 / (len(n) * 4)
    else:
        x, y, d = (int(v) for v in start)
        dist[int(index[x, y]), d * 2] = 1.0
    return dist


def fetch_model(fetch_map: FetchMap, start="hall") -> FactoredPOMDP:
    """The :class:`~dbelief.core.model.FactoredPOMDP` of a fetch map (docs/model.md §1-4).

    Hidden states: the map's free cells with their ``(x, y, l)``, in :attr:`FetchMap.free_cells`
    order. Context: ``c = d * 2 + h`` (heading, holding). Two successors per ``(a, c, n)``: the MDP
    table's outcome with probability ``p_success`` and, for a Move that fails (``move_success < 1``),
    staying put at :data:`~dbelief.domains.fetch.mdp.REWARD_STEP`. Every part is read off
    :meth:`FetchMap.mdp`, so the rules stay written once.

    Examples:
        >>> m = FetchMap(map=["1#2", "hhh"], areas="12h", hall="h", target=[0, 0], object=[0, 2])
        >>> model = fetch_model(m)
        >>> model.n_states, model.n_contexts, model.n_successors, model.context_names
        (5, 8, 2, ('heading', 'holding'))
    """
    mdp = fetch_map.mdp()
    H, W = fetch_map.shape
    free = fetch_map.tensors()["free"].reshape(-1)
    index = fetch_map.cell_index().reshape(-1)
    # (x, y, d, h, a) -> (a, d * 2 + h, cell), the free cells only
    rows = lambda t: t.permute(4, 2, 3, 0, 1).reshape(4, 8, H * W)[:, :, free]  # noqa: E731
    N = int(free.sum())
    here = torch.arange(N).expand(4, 8, N)
    context = torch.arange(8).view(1, 8, 1).expand(4, 8, N)
    pair = lambda ok, fail: torch.stack([ok, fail], -1)  # noqa: E731
    p = rows(mdp.p_success)
    cells = torch.tensor(fetch_map.free_cells, dtype=torch.long)
    area = fetch_map.tensors()["area"][cells[:, 0], cells[:, 1]]
    return FactoredPOMDP(
        attributes=dict(zip(ATTRIBUTES, fetch_map.sizes)),
        actions=ACTIONS,
        contexts={"heading": 4, "holding": 2},
        states=torch.stack([cells[:, 0], cells[:, 1], area], -1),
        successor=pair(index[rows(mdp.next_cell)], here),
        prob=pair(p, 1.0 - p),
        next_context=pair(rows(mdp.next_d * 2 + mdp.next_h.long()), context),
        reward=pair(rows(mdp.reward), torch.full((4, 8, N), REWARD_STEP, dtype=torch.float64)),
        terminated=pair(rows(mdp.terminated), torch.zeros(4, 8, N, dtype=torch.bool)),
        success=pair(rows(mdp.goal), torch.zeros(4, 8, N, dtype=torch.bool)),
        observation={a: fetch_map.observation_matrix(a) for a in ATTRIBUTES},
        start=start_distribution(fetch_map, start),
    )

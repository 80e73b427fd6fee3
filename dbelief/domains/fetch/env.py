"""The object fetching task as a batched TorchRL environment (paper Section IV, model §1-2)."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Categorical, Composite
from torchrl.envs import EnvBase

from dbelief.domains.fetch.grid import ATTRIBUTES, FetchMap, default_max_steps, generate_map, map_rows
from dbelief.domains.model_env import as_batch_size, step_specs
from dbelief.domains.fetch.mdp import REWARD_STEP

__all__ = ["FetchEnv", "GeneratedFetchEnv", "as_batch_size", "RENDER_MODES"]

#: What :meth:`FetchEnv.render` draws: the map as text, or as an RGB image.
RENDER_MODES = ("ansi", "rgb_array")


class FetchEnv(EnvBase):
    """The 13x13 object fetching task, all ``B`` envs stepped by batched torch ops.

    The robot's true state is ``(x, y, l, d, h)``; it observes ``obs_x, obs_y, obs_l`` through
    Eq. 8 and ``heading``, ``holding`` exactly (and, as every env of a
    :class:`~dbelief.core.model.FactoredPOMDP`, the context ``context = heading * 2 + holding``).
    :attr:`model` is the task's model (:func:`~dbelief.domains.fetch.grid.fetch_model`): this
    env is its fast sampler, one gather per step from the MDP table. Rewards, collisions and termination follow
    model §1: a step is a gather from the map's :class:`~dbelief.domains.fetch.mdp.FetchMDP` table, an
    observation an inverse-CDF lookup, with no host synchronisation. Episodes that finish are
    reset through TorchRL's ``"_reset"`` mask.

    Args:
        map, areas, hall, target, object, p, obs_radius, move_success, collision_ends_episode:
            see :class:`~dbelief.domains.fetch.grid.FetchMap`.
        max_steps: truncation length (>= 1).
        start: ``"hall"`` (uniform free hall cell and heading), ``"any"`` (any free cell but the
            object's) or ``[x, y, d]`` (fixed).
        return_state: also write the true ``("state", "x" | "y" | "l")`` (for fitting and
            diagnostics; policies must not read it).
        batch_size: ``B``, ``[B]`` or ``torch.Size([B])``.
        render_mode: ``"ansi"`` or ``"rgb_array"``: what :meth:`render` returns by default
            (``None``: pass the mode to :meth:`render`).
        device: torch device of all tensors.
        seed: seed of the env's own ``torch.Generator``.
        map_file: a text file of map rows (:func:`~dbelief.domains.fetch.grid.read_map_file`)
            that replaces ``map``, read when the env is built.

    Examples:
        >>> from omegaconf import OmegaConf
        >>> from dbelief.runtime.paths import CONF_DIR
        >>> cfg = OmegaConf.load(CONF_DIR / "env" / "fetch.yaml")
        >>> env = FetchEnv(**cfg, batch_size=[4], seed=0)
        >>> td = env.reset()
        >>> td["obs_x"].shape
        torch.Size([4])
    """

    def __init__(
        self,
        map: Sequence[str] | None = None,
        areas: str = "1c2h",
        hall: str = "h",
        target: Sequence[int] = (0, 0),
        object: Sequence[int] = (0, 12),
        p: float = 0.3,
        obs_radius: int = 2,
        max_steps: int = 200,
        move_success: float = 1.0,
        collision_ends_episode: bool = True,
        start="hall",
        return_state: bool = False,
        batch_size: int | Sequence[int] = (1,),
        device=None,
        seed: int | None = None,
        render_mode: str | None = None,
        map_file: str | None = None,
    ):
        self.map = FetchMap(
            map=map_rows(map, map_file), areas=areas, hall=hall, target=list(target), object=list(object),
            p=p, obs_radius=obs_radius, move_success=move_success,
            collision_ends_episode=collision_ends_episode,
        )
        if not (isinstance(max_steps, int) and max_steps >= 1):
            raise ValueError(f"max_steps must be an integer >= 1, got {max_steps!r}")
        if render_mode is not None and render_mode not in RENDER_MODES:
            raise ValueError(f"render_mode must be one of {RENDER_MODES} or None, got {render_mode!r}")
        super().__init__(batch_size=as_batch_size(batch_size), device=device)
        self.render_mode = render_mode
        self.max_steps = max_steps
        self.collision_ends_episode = self.map.collision_ends_episode
        self.return_state = bool(return_state)
        self.start = self._check_start(start)
        self.model = self.map.model(self.start)
        self._make_tables()
        self.rng = torch.Generator(device=self.device)
        self.rng.manual_seed(torch.seed() if seed is None else int(seed))
        self._make_specs()
        B = self.batch_size[0]
        # The state of env i is the flat index s = ((x * W + y) * 4 + d) * 2 + h of the MDP.
        self._s = torch.zeros(B, dtype=torch.long, device=self.device)
        self._t = torch.zeros(B, dtype=torch.long, device=self.device)
        self._obs = torch.zeros(3, B, dtype=torch.long, device=self.device)

    def _make_tables(self):
        """The MDP and the observation sampler as flat lookup tables on the env's device."""
        dev, mdp = self.device, self.map.mdp()
        tables = self.map.tensors()
        if self.start == "hall":
            start_cells = tables["hall_cells"]
        elif self.start == "any":
            start_cells = tables["start_cells"]
        else:
            start_cells = torch.tensor([self.start[:2]], dtype=torch.long)
        # the flat states of the start cells, facing North (d = 0), not holding
        self._start_states = mdp.state_index(start_cells[:, 0], start_cells[:, 1], 0, 0).to(dev)
        n = mdp.next_state.numel()
        # Two outcomes per (s, a), k = s * 4 + a: column 1 the table's successor (with
        # probability p_success), column 0 a failed Move's (stay, REWARD_STEP, not terminated).
        s = torch.arange(n) // 4
        two = lambda fail, ok: torch.stack([fail, ok.reshape(-1)], -1).reshape(-1).to(dev)  # noqa: E731
        self._next = two(s, mdp.next_state)
        self._reward = two(torch.full((n,), REWARD_STEP), mdp.reward.float())
        self._terminated = two(torch.zeros(n, dtype=torch.bool), mdp.terminated)
        self._goal = two(torch.zeros(n, dtype=torch.bool), mdp.goal)
        # float32 like the uniforms it is compared with, as `u < move_success` rounds it
        self._p_success = mdp.p_success.reshape(-1).to(dev, torch.float32)
        H, W = self.map.shape
        grid = torch.meshgrid(torch.arange(H), torch.arange(W), torch.arange(4), torch.arange(2), indexing="ij")
        x, y, d, h = (g.reshape(-1) for g in grid)
        area = tables["area"][x, y]
        self._heading, self._holding = d.to(dev), h.bool().to(dev)
        self._context = (d * 2 + h).to(dev)
        self._xyl = torch.stack([x, y, area]).to(dev)
        # Inverse CDF of Eq. 8 per state and attribute: the observation is the number of
        # entries of the value's CDF row (float32) that are <= a uniform u, clamped to M - 1.
        # Stored compactly and exactly as distinct thresholds with their multiplicities,
        # (3, S, m): the clamp drops the row's last entry (the row is sorted), and a threshold
        # that no float32 u in [0, 1) reaches is dropped; padding is +inf with weight 0.
        rows = [self._threshold_rows(a) for a in ATTRIBUTES]
        m = max(t.shape[1] for t, _ in rows)
        thresholds = torch.full((3, x.numel(), m), float("inf"))
        weights = torch.zeros(3, x.numel(), m, dtype=torch.uint8)  # uint8: a fast product with bools
        for k, ((t, w), v) in enumerate(zip(rows, (x, y, area.clamp_min(0)))):  # walls: never visited
            thresholds[k, :, : t.shape[1]], weights[k, :, : w.shape[1]] = t[v], w[v].to(torch.uint8)
        self._thresholds, self._weights = thresholds.to(dev), weights.to(dev)

    def _threshold_rows(self, attribute: str) -> tuple[torch.Tensor, torch.Tensor]:
        """Per value ``v``: the distinct entries below 1 of ``cumsum(Z[v])[:-1]`` in float32
        and how often each occurs, both ``(M, m)``, padded with +inf / 0."""
        cdf = self.map.observation_matrix(attribute).cumsum(-1).to(torch.float32)[:, :-1]
        below_one = torch.nextafter(torch.tensor(1.0), torch.tensor(0.0))  # the largest u
        out = []
        for row in cdf:
            t, w = torch.unique_consecutive(row, return_counts=True)
            keep = t <= below_one
            out.append((t[keep], w[keep]))
        m = max(len(t) for t, _ in out)
        pad = lambda v, fill: torch.cat([v, v.new_full((m - len(v),), fill)])  # noqa: E731
        return (torch.stack([pad(t, float("inf")) for t, _ in out]),
                torch.stack([pad(w, 0) for _, w in out]))

    # ------------------------------------------------------------------ config
    def _check_start(self, start):
        if isinstance(start, str):
            if start not in ("hall", "any"):
                raise ValueError(f"start must be 'hall', 'any' or [x, y, d], got {start!r}")
            return start
        try:
            x, y, d = (int(v) for v in start)
        except (TypeError, ValueError):
            raise ValueError(f"start must be 'hall', 'any' or [x, y, d], got {start!r}") from None
        if not self.map.is_free(x, y) or (x, y) == self.map.object:
            raise ValueError(f"start {[x, y, d]} is not a free cell other than the object's")
        if d not in range(4):
            raise ValueError(f"start heading must be in 0..3, got {d}")
        return (x, y, d)

    def _make_specs(self):
        B = self.batch_size
        M_x, M_y, M_l = self.map.sizes
        obs = {
            "obs_x": Categorical(M_x, shape=B, dtype=torch.long),
            "obs_y": Categorical(M_y, shape=B, dtype=torch.long),
            "obs_l": Categorical(M_l, shape=B, dtype=torch.long),
            "heading": Categorical(4, shape=B, dtype=torch.long),
            "holding": Categorical(2, shape=B, dtype=torch.bool),
            "context": Categorical(8, shape=B, dtype=torch.long),
            "success": Categorical(2, shape=(*B, 1), dtype=torch.bool),
        }
        if self.return_state:
            obs["state"] = Composite(
                x=Categorical(M_x, shape=B, dtype=torch.long),
                y=Categorical(M_y, shape=B, dtype=torch.long),
                l=Categorical(M_l, shape=B, dtype=torch.long),
                shape=B,
            )
        self.observation_spec = Composite(obs, shape=B)
        self.action_spec, self.reward_spec, self.full_done_spec = step_specs(B, 4)

    def _set_seed(self, seed: int | None):
        self.rng.manual_seed(int(seed) if seed is not None else torch.seed())

    # ------------------------------------------------------------------ dynamics
    def sample_observation(self, s: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """Eq. 8 observations ``(3, B)`` of states ``s`` by inverse CDF; ``u`` is ``(B, 3)``
        uniform in ``[0, 1)``, column k for attribute k: the number of CDF entries ``<= u`` (a
        ``u`` of exactly 0, which ``torch.rand`` can return, draws the first value of nonzero
        probability, never one outside the window)."""
        below = self._thresholds.index_select(1, s) <= u.t().unsqueeze(-1)
        return (below.view(torch.uint8) * self._weights.index_select(1, s)).sum(-1)  # int64

    def _observation(self, s: torch.Tensor, obs: torch.Tensor, success: torch.Tensor,
                     done: dict[str, torch.Tensor]) -> TensorDict:
        """The tensordict of ``n`` envs in states ``s`` ``(n,)`` with observations ``obs``
        ``(3, n)``: the observation keys, ``success`` and the ``done`` entries, all ``(n, ...)``."""
        n = s.shape[0]
        obs_x, obs_y, obs_l = obs.unbind(0)
        data = {
            "obs_x": obs_x, "obs_y": obs_y, "obs_l": obs_l,
            "heading": self._heading.index_select(0, s), "holding": self._holding.index_select(0, s),
            "context": self._context.index_select(0, s),
            "success": success, **done,
        }
        if self.return_state:
            x, y, l = self._xyl.index_select(1, s).unbind(0)
            data["state"] = TensorDict({"x": x, "y": y, "l": l}, batch_size=[n])
        return TensorDict(data, batch_size=[n], device=self.device)

    def reset_envs(self, idx: torch.Tensor | None = None) -> TensorDict:
        """Start a new episode in the envs ``idx`` (``(n,)`` int64 indices, increasing; ``None``:
        all ``B``) and return their first observations: a tensordict of batch ``(n,)`` with the
        keys of :meth:`reset`, ``done`` / ``terminated`` / ``truncated`` / ``success`` False.

        The start draws are made for all ``B`` envs whichever are reset, and the reset ones
        take theirs, so the generator's stream does not depend on which envs reset (the
        same draws as a full reset). Only the reset envs' observations are computed."""
        B = self.batch_size[0]
        n = self._start_states.shape[0]
        pick = torch.randint(n, (B,), generator=self.rng, device=self.device)
        d = (
            torch.full((B,), self.start[2], device=self.device)
            if isinstance(self.start, tuple)
            else torch.randint(4, (B,), generator=self.rng, device=self.device)
        )
        u = torch.rand(B, 3, generator=self.rng, device=self.device)
        if idx is None:
            s = torch.add(self._start_states.index_select(0, pick), d, alpha=2)
            obs = self.sample_observation(s, u)
            self._s, self._t, self._obs = s, torch.zeros_like(self._t), obs
            # a copy, so that writing into the returned tensordict never alters the env
            obs = obs.clone()
        else:
            s = torch.add(self._start_states.index_select(0, pick.index_select(0, idx)),
                          d.index_select(0, idx), alpha=2)
            obs = self.sample_observation(s, u.index_select(0, idx))
            # out of place: a tensor that state() returned stays as it was
            self._s = self._s.index_copy(0, idx, s)
            self._t = self._t.index_fill(0, idx, 0)
            self._obs = self._obs.index_copy(1, idx, obs)
        falses = torch.zeros(s.shape[0], 1, dtype=torch.bool, device=self.device)
        done = {"done": falses, "terminated": falses.clone(), "truncated": falses.clone()}
        return self._observation(s, obs, falses.clone(), done)

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        B = self.batch_size[0]
        mask = None
        if tensordict is not None and "_reset" in tensordict.keys():
            mask = tensordict.get("_reset").reshape(B)
        if mask is None or bool(mask.all()):
            return self.reset_envs()
        self.reset_envs(mask.nonzero().squeeze(-1))
        # TorchRL reads only the reset envs' rows; the others get their current observation.
        falses = torch.zeros(B, 1, dtype=torch.bool, device=self.device)
        done = {"done": falses, "terminated": falses.clone(), "truncated": falses.clone()}
        return self._observation(self._s, self._obs.clone(), falses.clone(), done)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        B = self.batch_size[0]
        a = tensordict.get("action").reshape(B).long()
        u = torch.rand(B, 4, generator=self.rng, device=self.device)
        k = torch.add(a, self._s, alpha=4)
        # The outcome column: 1 (the table's successor) unless a Move fails, u >= p_success.
        j = torch.add(u[:, 3] < self._p_success.index_select(0, k), k, alpha=2)
        self._s = self._next.index_select(0, j)
        reward, terminated, goal = (t.index_select(0, j) for t in (self._reward, self._terminated, self._goal))
        self._t = self._t + 1
        truncated = (self._t >= self.max_steps) & ~terminated
        self._obs = self.sample_observation(self._s, u[:, :3])
        done = {
            "reward": reward.unsqueeze(-1),
            "done": (terminated | truncated).unsqueeze(-1),
            "terminated": terminated.unsqueeze(-1),
            "truncated": truncated.unsqueeze(-1),
        }
        # A copy of the observations, so that writing into the returned tensordict never
        # alters the env.
        return self._observation(self._s, self._obs.clone(), goal.unsqueeze(-1), done)

    # ------------------------------------------------------------------ pictures
    def true_state(self, index: int = 0) -> tuple[tuple[int, int], int, bool]:
        """Env ``index``'s true ``((x, y), heading, holding)`` (for pictures; policies must not
        read it)."""
        B = self.batch_size[0]
        if not (isinstance(index, int) and -B <= index < B):
            raise ValueError(f"index must be an env index in [0, {B}), got {index!r}")
        s = int(self._s[index])
        x, y = (int(v) for v in self._xyl[:2, s])
        return (x, y), int(self._heading[s]), bool(self._holding[s])

    def render(self, mode: str | None = None, index: int = 0):
        """Env ``index`` (default 0) drawn as ``mode`` (default :attr:`render_mode`):
        ``"ansi"``, the map as text (:func:`dbelief.domains.fetch.viz.ansi`: walls ``#``, area letters,
        target ``T``, object ``O`` until held, the robot as an arrow ``^ > v <``); or
        ``"rgb_array"``, an ``(H, W, 3)`` uint8 image of the map with the robot
        (:func:`dbelief.domains.fetch.viz.map_image`). The belief is not the env's: ``python -m
        dbelief.render`` draws it."""
        from dbelief.domains.fetch import viz

        mode = self.render_mode if mode is None else mode
        if mode not in RENDER_MODES:
            raise ValueError(f"render mode must be one of {RENDER_MODES}, got {mode!r}")
        cell, heading, holding = self.true_state(index)
        if mode == "ansi":
            return viz.ansi(self.map, cell, heading, holding)
        return viz.map_image(self.map, cell, heading, holding)

    # ------------------------------------------------------------------ state for checkpoints
    def state(self) -> dict[str, torch.Tensor]:
        """Everything needed to continue the envs exactly (for checkpoints): the true
        ``x, y, d, h``, the step count ``t``, the last observations and the generator."""
        x, y, _ = self._xyl[:, self._s]
        return {
            "x": x, "y": y, "d": self._heading[self._s], "h": self._holding[self._s], "t": self._t,
            **{f"obs_{a}": v for a, v in zip(ATTRIBUTES, self._obs)},
            "rng": self.rng.get_state(),
        }

    def load_state(self, state: dict[str, torch.Tensor]) -> None:
        x, y, d, h = (state[k].to(self.device) for k in ("x", "y", "d", "h"))
        self._s = self.map.mdp().state_index(x, y, d, h)
        self._t = state["t"].to(self.device)
        self._obs = torch.stack([state[f"obs_{a}"].to(self.device) for a in ATTRIBUTES])
        self.rng.set_state(state["rng"])


class GeneratedFetchEnv(FetchEnv):
    """:class:`FetchEnv` on a generated map (:func:`~dbelief.domains.fetch.grid.generate_map`):
    ``size``, ``rooms`` and ``map_seed`` make the map, ``max_steps`` defaults to
    :func:`~dbelief.domains.fetch.grid.default_max_steps`; every other argument is the fetch env's.

    Examples:
        >>> env = GeneratedFetchEnv(size=25, rooms=4, map_seed=1, batch_size=2, seed=0)
        >>> env.map.shape, env.map.sizes, env.max_steps
        ((25, 25), (25, 25, 6), 200)
    """

    def __init__(self, size: int = 25, rooms: int = 4, map_seed: int = 0, max_steps: int | None = None,
                 **kwargs):
        for key in ("map", "map_file", "areas", "hall", "target", "object"):
            if key in kwargs:
                raise ValueError(f"env.{key}: a generated map makes its own {key}; use env=fetch "
                                 "to give a map")
        layout = generate_map(size, rooms, map_seed)
        self.size, self.rooms, self.map_seed = size, rooms, map_seed
        super().__init__(**layout, max_steps=default_max_steps(size) if max_steps is None else max_steps,
                         **kwargs)

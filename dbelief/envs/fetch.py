"""The object fetching task as a batched TorchRL environment (paper Section IV, SPEC §1-2)."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from dbelief.envs.grid import _DX, _DY, GRAB, MOVE, TURN_LEFT, TURN_RIGHT, FetchMap

__all__ = ["FetchEnv"]

REWARD_STEP, REWARD_COLLISION, REWARD_GRAB, REWARD_GOAL = -1.0, -10.0, 20.0, 100.0


class FetchEnv(EnvBase):
    """The 13x13 object fetching task, all ``B`` envs stepped by batched torch ops.

    The robot's true state is ``(x, y, l, d, h)``; it observes ``obs_x, obs_y, obs_l`` through
    Eq. 8 and ``heading``, ``holding`` exactly. Rewards, collisions and termination follow
    SPEC §1. Episodes that finish are reset through TorchRL's ``"_reset"`` mask.

    Args:
        map, areas, hall, target, object, p, obs_radius, move_success: see
            :class:`~dbelief.envs.grid.FetchMap`.
        max_steps: truncation length (>= 1).
        collision_ends_episode: whether a collision terminates the episode (SPEC §1).
        start: ``"hall"`` (uniform free hall cell and heading), ``"any"`` (any free cell but the
            object's) or ``[x, y, d]`` (fixed).
        return_state: also write the true ``("state", "x" | "y" | "l")`` (for fitting and
            diagnostics; policies must not read it).
        batch_size: ``[B]``.
        device: torch device of all tensors.
        seed: seed of the env's own ``torch.Generator``.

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
        map: Sequence[str],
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
        batch_size: Sequence[int] = (1,),
        device=None,
        seed: int | None = None,
    ):
        self.map = FetchMap(
            map=list(map), areas=areas, hall=hall, target=list(target), object=list(object),
            p=p, obs_radius=obs_radius, move_success=move_success,
        )
        if not (isinstance(max_steps, int) and max_steps >= 1):
            raise ValueError(f"max_steps must be an integer >= 1, got {max_steps!r}")
        batch_size = torch.Size(batch_size)
        if len(batch_size) != 1 or batch_size[0] < 1:
            raise ValueError(f"batch_size must be [B] with B >= 1, got {list(batch_size)}")
        super().__init__(batch_size=batch_size, device=device)
        self.max_steps = max_steps
        self.collision_ends_episode = bool(collision_ends_episode)
        self.return_state = bool(return_state)
        self.start = self._check_start(start)
        dev = self.device
        tables = self.map.tensors()
        self._area = tables["area"].to(dev)
        self._blocked = tables["blocked"].to(dev)
        if self.start == "hall":
            self._start_cells = tables["hall_cells"].to(dev)
        elif self.start == "any":
            self._start_cells = tables["start_cells"].to(dev)
        else:
            self._start_cells = torch.tensor([self.start[:2]], dtype=torch.long, device=dev)
        self._dxy = torch.tensor([_DX, _DY], dtype=torch.long, device=dev)
        # Inverse-CDF tables for sampling Eq. 8 observations: one row per true value.
        self._cdf = {a: self.map.observation_matrix(a).cumsum(-1).to(dev, torch.float32)
                     for a in ("x", "y", "l")}
        self._target = torch.tensor(self.map.target, device=dev)
        self._object = torch.tensor(self.map.object, device=dev)
        self.rng = torch.Generator(device=dev)
        self.rng.manual_seed(torch.seed() if seed is None else int(seed))
        self._make_specs()
        B = self.batch_size[0]
        zeros = lambda dtype: torch.zeros(B, dtype=dtype, device=dev)  # noqa: E731
        self._x, self._y, self._d = zeros(torch.long), zeros(torch.long), zeros(torch.long)
        self._h = zeros(torch.bool)
        self._t = zeros(torch.long)
        self._obs = {a: zeros(torch.long) for a in ("x", "y", "l")}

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
        self.action_spec = Categorical(4, shape=B, dtype=torch.long)
        self.reward_spec = Unbounded(shape=(*B, 1), dtype=torch.float32)
        done = Categorical(2, shape=(*B, 1), dtype=torch.bool)
        self.full_done_spec = Composite(
            done=done.clone(), terminated=done.clone(), truncated=done.clone(), shape=B
        )

    def _set_seed(self, seed: int | None):
        self.rng.manual_seed(int(seed) if seed is not None else torch.seed())

    # ------------------------------------------------------------------ dynamics
    def _sample_obs(self, l: torch.Tensor, u: torch.Tensor) -> dict[str, torch.Tensor]:
        """Eq. 8 by inverse CDF; ``u`` is ``(B, 3)`` uniform."""
        out = {}
        for k, (a, v) in enumerate((("x", self._x), ("y", self._y), ("l", l))):
            cdf = self._cdf[a][v]
            out[a] = (cdf < u[:, k : k + 1]).sum(-1).clamp_max(cdf.shape[-1] - 1)
        return out

    def _observation(self, success: torch.Tensor) -> TensorDict:
        B = self.batch_size
        data = {
            "obs_x": self._obs["x"].clone(),
            "obs_y": self._obs["y"].clone(),
            "obs_l": self._obs["l"].clone(),
            "heading": self._d.clone(),
            "holding": self._h.clone(),
            "success": success,
        }
        if self.return_state:
            data["state"] = TensorDict(
                {"x": self._x.clone(), "y": self._y.clone(), "l": self._area[self._x, self._y]},
                batch_size=B,
            )
        return TensorDict(data, batch_size=B, device=self.device)

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        B = self.batch_size[0]
        mask = None
        if tensordict is not None and "_reset" in tensordict.keys():
            mask = tensordict.get("_reset").reshape(B)
        if mask is None:
            mask = torch.ones(B, dtype=torch.bool, device=self.device)
        n = self._start_cells.shape[0]
        pick = torch.randint(n, (B,), generator=self.rng, device=self.device)
        d = (
            torch.full((B,), self.start[2], device=self.device)
            if isinstance(self.start, tuple)
            else torch.randint(4, (B,), generator=self.rng, device=self.device)
        )
        cells = self._start_cells[pick]
        self._x = torch.where(mask, cells[:, 0], self._x)
        self._y = torch.where(mask, cells[:, 1], self._y)
        self._d = torch.where(mask, d, self._d)
        self._h = self._h & ~mask
        self._t = torch.where(mask, torch.zeros_like(self._t), self._t)
        u = torch.rand(B, 3, generator=self.rng, device=self.device)
        obs = self._sample_obs(self._area[self._x, self._y], u)
        self._obs = {a: torch.where(mask, obs[a], self._obs[a]) for a in obs}
        out = self._observation(torch.zeros(B, 1, dtype=torch.bool, device=self.device))
        falses = torch.zeros(B, 1, dtype=torch.bool, device=self.device)
        out.update({"done": falses, "terminated": falses.clone(), "truncated": falses.clone()})
        return out

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        B = self.batch_size[0]
        a = tensordict.get("action").reshape(B).long()
        x, y, d, h = self._x, self._y, self._d, self._h
        u = torch.rand(B, 4, generator=self.rng, device=self.device)
        fx = x + self._dxy[0, d]
        fy = y + self._dxy[1, d]
        move = a == MOVE
        blocked = self._blocked[x, y, d, h.long()]
        collide = move & blocked
        moved = move & ~blocked & (u[:, 3] < self.map.move_success)
        nx = torch.where(moved, fx, x)
        ny = torch.where(moved, fy, y)
        grabbed = (a == GRAB) & ~h & (fx == self._object[0]) & (fy == self._object[1])
        goal = moved & h & (nx == self._target[0]) & (ny == self._target[1])
        nd = torch.where(a == TURN_LEFT, (d + 3) % 4, torch.where(a == TURN_RIGHT, (d + 1) % 4, d))
        reward = torch.full((B,), REWARD_STEP, device=self.device)
        reward = torch.where(collide, REWARD_COLLISION, reward)
        reward = torch.where(grabbed, REWARD_GRAB, reward)
        reward = torch.where(goal, REWARD_GOAL, reward)
        terminated = goal | (collide & self.collision_ends_episode)
        self._x, self._y, self._d, self._h = nx, ny, nd, h | grabbed
        self._t = self._t + 1
        truncated = (self._t >= self.max_steps) & ~terminated
        self._obs = self._sample_obs(self._area[nx, ny], u[:, :3])
        out = self._observation(goal.unsqueeze(-1))
        out.update({
            "reward": reward.unsqueeze(-1),
            "done": (terminated | truncated).unsqueeze(-1),
            "terminated": terminated.unsqueeze(-1),
            "truncated": truncated.unsqueeze(-1),
        })
        return out

    # ------------------------------------------------------------------ state for checkpoints
    def state(self) -> dict[str, torch.Tensor]:
        """Everything needed to continue the envs exactly (for checkpoints)."""
        return {
            "x": self._x, "y": self._y, "d": self._d, "h": self._h, "t": self._t,
            **{f"obs_{a}": v for a, v in self._obs.items()},
            "rng": self.rng.get_state(),
        }

    def load_state(self, state: dict[str, torch.Tensor]) -> None:
        self._x, self._y, self._d = (state[k].to(self.device) for k in ("x", "y", "d"))
        self._h, self._t = state["h"].to(self.device), state["t"].to(self.device)
        self._obs = {a: state[f"obs_{a}"].to(self.device) for a in ("x", "y", "l")}
        self.rng.set_state(state["rng"])

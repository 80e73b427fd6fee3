"""One fetch env behind gymnasium's API, registered as ``dbelief/Fetch-v0``.

A thin adapter over :class:`~dbelief.envs.fetch.FetchEnv` with ``batch_size=[1]``, so the
dynamics are the same code. Its default map is the one in ``conf/env/fetch.yaml``.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces

from dbelief import _gym_registration
from dbelief.envs.fetch import FetchEnv
from dbelief.runtime.paths import CONF_DIR

__all__ = ["FetchGymEnv", "default_env_config", "ENV_ID"]

ENV_ID = _gym_registration.ENV_ID
_CONF = CONF_DIR / "env" / "fetch.yaml"


def default_env_config() -> dict:
    """The keys of ``conf/env/fetch.yaml`` (the default map and task settings)."""
    from omegaconf import OmegaConf

    if not _CONF.is_file():
        raise FileNotFoundError(
            f"default env config {_CONF} not found; pass the env's keyword arguments "
            "(map=..., target=..., ...) to gymnasium.make explicitly"
        )
    return OmegaConf.to_container(OmegaConf.load(_CONF), resolve=True)


class FetchGymEnv(gym.Env):
    """``gymnasium.Env`` for one fetch episode at a time.

    Observations are a dict of ``obs_x, obs_y, obs_l, heading, holding`` (ints); the action is
    ``Discrete(4)``. Keyword arguments override those of ``conf/env/fetch.yaml``.

    Examples:
        >>> import gymnasium as gym, dbelief
        >>> env = gym.make("dbelief/Fetch-v0")
        >>> obs, info = env.reset(seed=0)
        >>> sorted(obs)
        ['heading', 'holding', 'obs_l', 'obs_x', 'obs_y']
    """

    metadata = {"render_modes": []}

    def __init__(self, **kwargs):
        cfg = {**default_env_config(), **kwargs} if "map" not in kwargs else dict(kwargs)
        self._env = FetchEnv(**cfg, batch_size=[1], seed=0)
        M_x, M_y, M_l = self._env.map.sizes
        self.observation_space = spaces.Dict({
            "obs_x": spaces.Discrete(M_x),
            "obs_y": spaces.Discrete(M_y),
            "obs_l": spaces.Discrete(M_l),
            "heading": spaces.Discrete(4),
            "holding": spaces.Discrete(2),
        })
        self.action_space = spaces.Discrete(4)
        self._td = None

    def _obs(self, td) -> dict:
        return {k: np.int64(td.get(k).reshape(()).item()) for k in self.observation_space.spaces}

    def reset(self, *, seed: int | None = None, options=None):
        super().reset(seed=seed)
        # The torch generator is seeded from gymnasium's np_random, so reset(seed=s) is
        # reproducible and an unseeded reset continues the seeded stream.
        self._env.set_seed(int(self.np_random.integers(2**62)))
        self._td = self._env.reset()
        return self._obs(self._td), {}

    def step(self, action):
        if self._td is None:
            raise RuntimeError("call reset() before step()")
        if not self.action_space.contains(action):
            raise ValueError(f"action must be in 0..3, got {action!r}")
        self._td.set("action", torch.tensor([int(action)]))
        nxt = self._env.step(self._td).get("next")
        self._td = nxt
        info = {"success": bool(nxt.get("success").item())}
        return (
            self._obs(nxt), float(nxt.get("reward").item()),
            bool(nxt.get("terminated").item()), bool(nxt.get("truncated").item()), info,
        )


def register() -> None:
    """Register ``dbelief/Fetch-v0`` (``import dbelief`` already does, cheaply)."""
    _gym_registration.register(gym)

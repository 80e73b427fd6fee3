"""Registers ``dbelief/Fetch-v0`` with gymnasium without importing gymnasium.

``import dbelief`` must stay cheap, yet ``gymnasium.make("dbelief/Fetch-v0")`` should work after
it. If gymnasium is already imported the id is registered at once; otherwise a one-shot import
hook registers it right after gymnasium's own import finishes. The registration only records
the entry point string, so neither path imports TorchRL.
"""

from __future__ import annotations

import importlib.abc
import importlib.machinery
import sys

ENV_ID = "dbelief/Fetch-v0"
ENTRY_POINT = "dbelief.runtime.gym:FetchGymEnv"
MAX_EPISODE_STEPS = 200  # the default map's max_steps (conf/env/fetch.yaml); the env truncates itself too


def register(gym_module=None) -> None:
    gym = gym_module or sys.modules["gymnasium"]
    if ENV_ID not in gym.registry:
        gym.register(id=ENV_ID, entry_point=ENTRY_POINT, max_episode_steps=MAX_EPISODE_STEPS)


class _RegisterAfterImport(importlib.abc.MetaPathFinder):
    """Wraps gymnasium's loader so that the id is registered once the module has executed."""

    def __init__(self):
        self._looking = False

    def find_spec(self, fullname, path, target=None):
        # ``importlib.util.find_spec("gymnasium")`` (TorchRL probes for it) also lands here
        # without importing, so the hook stays until a wrapped loader has actually run.
        if fullname != "gymnasium" or self._looking:
            return None
        self._looking = True
        try:
            spec = importlib.machinery.PathFinder.find_spec(fullname, path)
        finally:
            self._looking = False
        if spec is None or spec.loader is None:
            return spec
        loader, finder = spec.loader, self
        original = loader.exec_module

        def exec_module(module):
            original(module)
            if finder in sys.meta_path:
                sys.meta_path.remove(finder)
            register(module)

        loader.exec_module = exec_module
        return spec


def install() -> None:
    if "gymnasium" in sys.modules:
        register()
    elif not any(isinstance(f, _RegisterAfterImport) for f in sys.meta_path):
        sys.meta_path.insert(0, _RegisterAfterImport())

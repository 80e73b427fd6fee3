"""Environments: the fetch map (SPEC §1-4) and the batched fetch env."""

from dbelief.envs.fetch import FetchEnv
from dbelief.envs.grid import ACTIONS, ATTRIBUTES, HEADINGS, FetchMap

__all__ = ["FetchEnv", "FetchMap", "ACTIONS", "ATTRIBUTES", "HEADINGS"]

"""Shared fixtures: configs come from conf/ through Hydra's compose API (one source of truth)."""

import sys
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir

from dbelief.domains.fetch import FetchEnv

CONF = str(Path(__file__).resolve().parents[1] / "conf")


def make_cfg(*overrides: str, config: str = "config"):
    """Compose ``conf/<config>.yaml`` (``config``, ``fit`` or ``belief_eval``) with overrides."""
    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        return compose(config, overrides=list(overrides))


@pytest.fixture
def cfg():
    return make_cfg()


@pytest.fixture(scope="session")
def env_kwargs():
    from omegaconf import OmegaConf

    return OmegaConf.to_container(make_cfg().env, resolve=True)


@pytest.fixture(scope="session")
def fetch_map(env_kwargs):
    return FetchEnv(**env_kwargs, batch_size=[1], seed=0).map


# The overrides behind tiny(), also for runs of ``python -m dbelief.train`` in a subprocess.
TINY = [
    "train.episodes=60", "train.num_envs=8", "train.log_interval=20",
    "train.checkpoint_interval=40", "train.progress=false",
    "eval.episodes=20", "eval.num_envs=5",
]


def tiny(*overrides: str, tmp_path=None):
    """A config shrunk for an end-to-end run in a couple of seconds."""
    base = list(TINY)
    if tmp_path is not None:
        base.append(f"output_dir={tmp_path}")
    return make_cfg(*base, *overrides)


def pytest_collection_modifyitems(config, items):
    """Tests marked ``cuda`` run where a GPU is present and are skipped, saying why, elsewhere."""
    import torch

    if torch.cuda.is_available():
        return
    skip = pytest.mark.skip(reason="marked cuda: no CUDA GPU here")
    for item in items:
        if "cuda" in item.keywords:
            item.add_marker(skip)


@pytest.fixture(autouse=True)
def _fresh_dynamo():
    """Forget what ``torch.compile`` cached in a test: compiled steps of one test's modules
    would otherwise count towards Dynamo's recompile limit (8 per code object) in the next
    ones, and a ``fullgraph`` trace past that limit fails whichever test comes eighth."""
    yield
    dynamo = sys.modules.get("torch._dynamo")
    if dynamo is not None:
        dynamo.reset()


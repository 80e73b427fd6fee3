"""Where the packaged Hydra config lives."""

from __future__ import annotations

from pathlib import Path

#: The Hydra config folder (``conf/`` at the repository's top level).
CONF_DIR = Path(__file__).resolve().parents[2] / "conf"

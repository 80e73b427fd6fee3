"""``python -m dbelief.train --help``: every config group with its options, one line each.

The lines are read from the option files themselves (the first sentence of each file's leading
comment), so the help lists what ``conf/`` holds and never goes stale. The help template
(``conf/hydra/help/dbelief.yaml``) calls :func:`groups_help` through the OmegaConf resolver
``dbelief_groups``, registered when :mod:`dbelief.runtime.paths` is imported (every entry point
imports it before ``@hydra.main`` runs).
"""

from __future__ import annotations

import re
from pathlib import Path

__all__ = ["config_groups", "describe", "groups_help", "RESOLVER", "HELP_FLAGS"]

RESOLVER = "dbelief_groups"
# Groups of Hydra's own that dbelief sets, listed after dbelief's.
HYDRA_GROUPS = ("hydra/launcher",)


def describe(path: Path) -> str:
    """The first sentence of the leading ``#`` comment of a YAML file (``# @package`` lines
    skipped), on one line; ``""`` if it has none."""
    lines = []
    for line in Path(path).read_text().splitlines():
        if not line.startswith("#"):
            break
        text = line.lstrip("#").strip()
        if not text.startswith("@package"):
            lines.append(text)
    return _first_sentence(" ".join(lines))


def _first_sentence(text: str) -> str:
    """Up to the first ``.`` before a capital letter or the end, or ``;`` / ``:`` before a
    space, outside brackets (so ``Eq. 7`` and ``(x, y; l ...)`` do not end it)."""
    depth = 0
    for i, c in enumerate(text):
        depth += (c in "([{") - (c in ")]}")
        rest = text[i + 1:i + 3]
        if depth == 0 and (
                (c == "." and (rest == "" or re.match(r"\s[A-Z`]", rest)))
                or (c in ";:" and rest[:1] in ("", " "))):
            return text[:i + (c == ".")]
    return text


def config_groups(conf_dir: Path) -> dict[str, dict[str, str]]:
    """``{group: {option: description}}`` for every folder of ``conf_dir`` holding option files
    (dbelief's own groups first, then :data:`HYDRA_GROUPS`)."""
    conf_dir = Path(conf_dir)
    groups = sorted(str(p.relative_to(conf_dir)) for p in conf_dir.iterdir()
                    if p.is_dir() and any(p.glob("*.yaml")))
    groups += [g for g in HYDRA_GROUPS if (conf_dir / g).is_dir()]
    return {g: {p.stem: describe(p) for p in sorted((conf_dir / g).glob("*.yaml"))}
            for g in groups}


def groups_help(conf_dir: Path) -> str:
    """The groups of :func:`config_groups` as indented text: ``group=`` then one line per
    option."""
    out = []
    for group, options in config_groups(conf_dir).items():
        out.append(f"{group}=")
        width = max(map(len, options))
        out += [f"  {name:<{width}}  {text}".rstrip() for name, text in options.items()]
    return "\n".join(out)


def register(conf_dir: Path) -> None:
    """Register the resolver ``${dbelief_groups:}`` (idempotent)."""
    from omegaconf import OmegaConf

    if not OmegaConf.has_resolver(RESOLVER):
        OmegaConf.register_new_resolver(RESOLVER, lambda: groups_help(conf_dir))


HELP_FLAGS = ("--help", "-h", "--hydra-help")

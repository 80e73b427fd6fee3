"""Belief variants named on a command line: ``"proposed"`` or ``"filter/method"`` such as
``"factored/normal"`` (model §3, §6), applied to a composed config.

``python -m dbelief.render render.methods=[normal,proposed]`` and the gymnasium env's
``belief=...`` option name the belief this way. A method is a file ``conf/method/<name>.yaml``;
a filter is a file ``conf/filter/<name>.yaml``. ``"exact"`` alone names the exact joint filter
(``filter=exact method=normal``; it takes no revision).
"""

from __future__ import annotations

from omegaconf import DictConfig, OmegaConf, open_dict

from dbelief.runtime.paths import CONF_DIR

__all__ = ["compose_config", "variant_config", "known", "Variant"]


def compose_config(overrides=()) -> DictConfig:
    """``conf/config.yaml`` composed with ``overrides`` (Hydra's compose API), inside a Hydra
    app or outside one."""
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    if GlobalHydra.instance().is_initialized():
        return compose("config", overrides=list(overrides))
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        return compose("config", overrides=list(overrides))


def known(group: str) -> list[str]:
    """The options of config group ``group`` (``method``, ``filter``): its yaml files."""
    return sorted(p.stem for p in (CONF_DIR / group).glob("*.yaml"))


class Variant:
    """A parsed ``"[filter/]method"``: :attr:`filter` (``None`` where not given), :attr:`method`
    and :attr:`label` (the text as given, for titles)."""

    def __init__(self, spec: str, where: str = "method"):
        if not isinstance(spec, str) or not spec.strip("/ "):
            raise ValueError(f"{where}: expected 'method' or 'filter/method', got {spec!r}")
        parts = spec.split("/")
        if len(parts) > 2 or not all(parts):
            raise ValueError(f"{where}: expected 'method' or 'filter/method', got {spec!r}")
        self.filter, self.method = (None, parts[0]) if len(parts) == 1 else parts
        self.label, self.where = spec, where
        if spec == "exact":
            # The exact joint filter takes no revision: "exact" alone is short for exact/normal.
            self.filter, self.method = "exact", "normal"
        if self.method not in known("method"):
            raise ValueError(f"{where}: unknown method {self.method!r} in {spec!r} (known: {known('method')})")
        if self.filter is not None and self.filter not in known("filter"):
            raise ValueError(f"{where}: unknown filter {self.filter!r} in {spec!r} (known: {known('filter')})")


def variant_config(cfg: DictConfig, spec: str, where: str = "method") -> DictConfig:
    """A copy of ``cfg`` whose ``method`` (and ``filter``, where named) are those of ``spec``;
    every other key (the env, the knowledge, the learner) is ``cfg``'s."""
    v = Variant(spec, where)
    out = cfg.copy()
    with open_dict(out):
        out.method = OmegaConf.load(CONF_DIR / "method" / f"{v.method}.yaml")
        if v.filter is not None:
            out.filter = OmegaConf.load(CONF_DIR / "filter" / f"{v.filter}.yaml")
    return out

"""Where the Hydra config lives, installed or not.

The config stays at the repository's top level (``conf/``) and ships inside the wheel as the
package ``dbelief.conf`` (pyproject's ``package-dir`` maps one onto the other), so an installed
run and a run from a checkout read the same files.
"""

from __future__ import annotations

import importlib.resources
from pathlib import Path

__all__ = ["CONF_DIR", "find_conf_dir", "refuse_removed_options", "REMOVED_OPTIONS"]

#: Command-line options that are gone, with what replaces them: refused with that line for one
#: release (0.2), and listed nowhere (not in ``--help``, not as a config file).
REMOVED_OPTIONS = {
    "method=exact": "method=exact is gone: the exact joint filter is the filter group's now, "
                    "use filter=exact method=normal",
}


def refuse_removed_options(argv) -> None:
    """Exit with status 1 and the one line of :data:`REMOVED_OPTIONS` where ``argv`` (the
    command's overrides) names a removed option; do nothing otherwise."""
    for arg in argv:
        message = REMOVED_OPTIONS.get(str(arg).strip())
        if message is not None:
            import sys

            print(f"error: {message}", file=sys.stderr)
            raise SystemExit(1)


def find_conf_dir() -> Path:
    """The config folder: ``conf/`` of the checkout this code runs from, else ``dbelief.conf``.

    A checkout (an editable install, or the repository root on ``sys.path``) is looked at first:
    with the repository root merely on ``sys.path`` ``dbelief.conf`` does not import at all, and
    when several checkouts share one interpreter an editable install of another one would map
    ``dbelief.conf`` to *its* ``conf/``, not to the one beside the code that runs. Otherwise
    (an installed wheel) it is read with :mod:`importlib.resources`.

    Raises:
        FileNotFoundError: if neither exists, or the package sits in an archive (Hydra needs a
            folder on disk).
    """
    checkout = Path(__file__).resolve().parents[2]
    if (checkout / "pyproject.toml").is_file() and (checkout / "conf" / "config.yaml").is_file():
        return checkout / "conf"
    try:
        packaged = importlib.resources.files("dbelief.conf")
    except ModuleNotFoundError:
        packaged = None
    if not isinstance(packaged, Path) or not (packaged / "config.yaml").is_file():
        raise FileNotFoundError(
            f"dbelief's Hydra config not found: no conf/ in a checkout at {checkout} and no "
            f"package dbelief.conf on disk (got {packaged!r}); reinstall dbelief"
        )
    return packaged


#: The Hydra config folder, an absolute path (as Hydra's ``config_path`` wants it).
CONF_DIR = find_conf_dir()


def _register_help() -> None:
    from dbelief.runtime.confhelp import register

    register(CONF_DIR)


_register_help()  # for the --help template of conf/hydra/help/dbelief.yaml

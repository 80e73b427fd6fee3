"""Output files written atomically: to a temporary file beside the target, then renamed, so a
crash mid-write never leaves a half-written file in place. They get the permissions
that ``open()`` would give them (``0o666`` less the umask), so colleagues can read a run dir on
a shared disk just as they read its ``metrics.csv``."""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path

__all__ = ["atomic_write", "write_json", "file_mode", "remove_temporaries"]


def file_mode() -> int:
    """The mode a newly created file gets from ``open()``: ``0o666`` less the process umask.

    ``tempfile.mkstemp`` creates its file ``0o600`` whatever the umask, so the renamed file must
    be given this mode explicitly. The umask can only be read by setting it, so it is set back
    at once.
    """
    umask = os.umask(0o077)
    os.umask(umask)
    return 0o666 & ~umask


def _temporary(path: Path) -> tuple[str, str]:
    """The prefix and suffix of :func:`atomic_write`'s temporary files for ``path``."""
    return f".{path.name}.", ".tmp"


def remove_temporaries(folder: Path) -> list[Path]:
    """Remove the temporary files that :func:`atomic_write` left in ``folder`` when its process
    was killed mid-write (never read; only one run writes into a run dir). Returns them."""
    stale = [p for p in Path(folder).glob(".*.tmp") if p.is_file()]
    for p in stale:
        p.unlink(missing_ok=True)
    return stale


def atomic_write(path: Path, write) -> None:
    """Call ``write(file)`` on a temporary file in ``path``'s folder, then rename it to ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    prefix, suffix = _temporary(path)
    fd, tmp = tempfile.mkstemp(prefix=prefix, suffix=suffix, dir=path.parent)
    try:
        os.fchmod(fd, file_mode())
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def write_json(path: Path, data) -> None:
    """``data`` as indented JSON with a final newline, written atomically."""
    atomic_write(path, lambda f: f.write((json.dumps(data, indent=2) + "\n").encode()))

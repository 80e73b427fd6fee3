"""``metrics.csv``: one row per logging interval (the ``train/...`` metrics of the
interval's episodes)."""

from __future__ import annotations

import csv
import io
from pathlib import Path

from dbelief._files import atomic_write

__all__ = ["MetricsCSV"]


class MetricsCSV:
    """Appends rows with the columns ``fields`` (extra keys of a row are ignored).

    A resumed run passes ``resumed_at``, the episodes of its checkpoint: rows that the stopped
    run logged after that checkpoint are dropped when the first new row is written (the resumed
    run logs them again), so a resume that fails before then leaves the file as it was.
    """

    def __init__(self, path: Path, fields: list[str], resumed_at: int | None = None):
        self.path, self.fields, self.resumed_at = Path(path), fields, resumed_at
        if resumed_at is None:
            with open(self.path, "w", newline="") as f:
                csv.DictWriter(f, fieldnames=fields).writeheader()

    def write(self, row: dict) -> None:
        if self.resumed_at is not None:
            self._rewrite_after_resume(row)
            return
        with open(self.path, "a", newline="") as f:
            csv.DictWriter(f, fieldnames=self.fields, extrasaction="ignore").writerow(row)

    def _rewrite_after_resume(self, row: dict) -> None:
        kept = []
        if self.path.is_file():
            with open(self.path, newline="") as f:
                kept = [r for r in csv.DictReader(f) if int(r["episodes"]) <= self.resumed_at]
        buf = io.StringIO()
        w = csv.DictWriter(buf, fieldnames=self.fields, extrasaction="ignore")
        w.writeheader()
        w.writerows([*kept, row])
        atomic_write(self.path, lambda f: f.write(buf.getvalue().encode()))
        self.resumed_at = None

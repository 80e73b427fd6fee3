"""Where a run's metrics go, in one place (:class:`MetricsSink`): ``metrics.csv``, one row per
logging interval (the ``train/...`` metrics of the interval's episodes), is the record
(``dbelief.report`` reads it); TorchRL's logger (``logger.backend``: ``tensorboard``, ``wandb``)
only mirrors it."""

from __future__ import annotations

import csv
import io
from pathlib import Path

from dbelief._files import atomic_write
from dbelief.runtime.loggers import log_scalars

__all__ = ["MetricsCSV", "MetricsSink"]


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


class MetricsSink:
    """The one way a run's metrics leave it: every training row is appended to ``metrics.csv``
    (:class:`MetricsCSV`, the record) and, where a TorchRL logger is given, mirrored to it as
    the scalars ``train/<column>`` at the row's ``episodes``; the evaluation (whose record is
    ``eval.json``) is mirrored as ``eval/<key>``.

    Args:
        csv: the run's ``metrics.csv``.
        logger: TorchRL's logger (:func:`~dbelief.runtime.loggers.make_logger`), or ``None``
            (``logger.backend=null``, the default): nothing but ``metrics.csv``.
    """

    def __init__(self, csv: MetricsCSV, logger=None):
        self.csv, self.logger = csv, logger

    def write(self, row: dict) -> None:
        """One training row: into ``metrics.csv``, then the logger's ``train/...`` scalars."""
        self.csv.write(row)
        log_scalars(self.logger, "train", row, int(row["episodes"]))

    def evaluation(self, result: dict, step: int) -> None:
        """The final evaluation's numbers as the logger's ``eval/...`` scalars at ``step``
        (the training episodes); ``eval.json`` holds the record."""
        log_scalars(self.logger, "eval", result, step)

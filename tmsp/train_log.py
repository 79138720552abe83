"""The training log: one row per epoch in ``log.csv`` and the same scalars as TensorBoard events
in the same folder (``tensorboard --logdir OUT``)."""

from __future__ import annotations

import csv
import os
from pathlib import Path
from types import TracebackType

LOG = "log.csv"
EVENTS_GLOB = "events.out.tfevents.*"  # TensorBoard's event file names
LOG_COLUMNS = ["epoch", "train_loss", "val_loss", "val_accuracy", "val_auroc", "seconds"]
FORMATS = dict(train_loss=".5f", val_loss=".5f", val_accuracy=".4f", val_auroc=".4f", seconds=".1f")


class EpochLog:
    """``log.csv`` in ``folder`` holding its header and the rows of the first ``completed`` epochs
    only (a killed run may have logged an epoch whose state it did not save), opened for appending;
    TensorBoard events beside it, one event file that mirrors those rows (as the CSV rounds them
    for the kept epochs). ``write`` adds one epoch
    to both.

    A resumed run rewrites the events from the kept rows rather than purging the killed run's
    (``purge_step``): TensorBoard orders event files by name, and two written in the same second
    can sort in the wrong order (the writer counter's 9 before 10), which would keep the purged steps."""

    def __init__(self, folder: Path, completed: int):
        from torch.utils.tensorboard import SummaryWriter  # heavy: only when training

        path = Path(folder) / LOG
        rows: list[list[str]] = []
        if completed and path.is_file():
            with open(path, newline="") as f:
                rows = [r for r in list(csv.reader(f))[1:] if r and r[0].isdigit() and int(r[0]) < completed]
        tmp = path.with_name(path.name + ".tmp")
        with open(tmp, "w", newline="") as f:
            csv.writer(f).writerows([LOG_COLUMNS, *rows])
        os.replace(tmp, path)
        self.csv = open(path, "a", newline="")
        for old_events in Path(folder).glob(EVENTS_GLOB):
            old_events.unlink()
        self.events = SummaryWriter(log_dir=str(folder))
        for row in rows:
            self._add_scalars(int(row[0]), dict(zip(LOG_COLUMNS[1:], map(float, row[1:]))))

    def write(self, epoch: int, **values: float) -> None:
        """One epoch's row: every column of ``LOG_COLUMNS`` but ``epoch`` as a keyword."""
        if set(values) != set(LOG_COLUMNS[1:]):
            raise ValueError(f"an epoch's row needs {LOG_COLUMNS[1:]}, got {sorted(values)}")
        csv.writer(self.csv).writerow([epoch, *(format(values[c], FORMATS[c]) for c in LOG_COLUMNS[1:])])
        self.csv.flush()
        self._add_scalars(epoch, values)

    def _add_scalars(self, epoch: int, values: dict[str, float]) -> None:
        for column in LOG_COLUMNS[1:]:
            self.events.add_scalar(column, values[column], global_step=epoch)
        self.events.flush()

    def close(self) -> None:
        """Close the CSV file and the event writer."""
        self.csv.close()
        self.events.close()

    def __enter__(self) -> EpochLog:
        return self

    def __exit__(self, kind: type[BaseException] | None, error: BaseException | None, tb: TracebackType | None) -> None:
        self.close()

from __future__ import annotations

import csv

from tmsp.train_log import EVENTS_GLOB, LOG, EpochLog


def scalars(folder, tag="val_loss"):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(str(folder))
    events.Reload()
    return [(e.step, round(e.value, 5)) for e in events.Scalars(tag)]


def row(loss):
    return dict(train_loss=loss, val_loss=loss, val_accuracy=0.5, val_auroc=0.5, seconds=1.0)


def test_a_resumed_log_keeps_the_completed_epochs_once_whatever_the_event_file_names(tmp_path):
    with EpochLog(tmp_path, completed=0) as log:
        for epoch in range(4):
            log.write(epoch, **row(1.0 + epoch))
    # The killed run's event file named so that it sorts after any new one (as a same-second file
    # with writer counter 9 sorts after one with 10): a purge-by-step would come before it and fail.
    (old,) = tmp_path.glob(EVENTS_GLOB)
    old.rename(tmp_path / "events.out.tfevents.9999999999.host.1.9")
    with EpochLog(tmp_path, completed=2) as log:
        for epoch in (2, 3):
            log.write(epoch, **row(10.0 + epoch))
    assert scalars(tmp_path) == [(0, 1.0), (1, 2.0), (2, 12.0), (3, 13.0)]
    assert len(list(tmp_path.glob(EVENTS_GLOB))) == 1
    rows = list(csv.DictReader(open(tmp_path / LOG)))
    assert [(r["epoch"], r["val_loss"]) for r in rows] == [("0", "1.00000"), ("1", "2.00000"), ("2", "12.00000"), ("3", "13.00000")]


def test_a_fresh_log_discards_nothing_it_did_not_write(tmp_path):
    with EpochLog(tmp_path, completed=0) as log:
        log.write(0, **row(3.0))
    assert scalars(tmp_path) == [(0, 3.0)]

"""The learner's book of epoch rows and evaluations: which results count, and the order rows
leave in."""

from __future__ import annotations

import math

from bher.learner.evaluations import EvaluationBook


def test_results_count_for_waiting_rows_or_this_learner_s_weights_only() -> None:
    book = EvaluationBook("now")
    book.close_epoch(3, {"epoch": 3})  # closed before the checkpoint: will not be retrained
    # epoch 4 was trained by the learner before a restart and will be trained again: its old
    # result (another instance) is not this run's; epoch 5's is of this learner's own weights
    book.take({3: (0.5, "before"), 4: (0.9, "before"), 5: (0.7, "now")})
    assert book.results == {3: 0.5, 5: 0.7}
    book.take({3: (0.0, "now")})  # a result already in is not replaced
    assert book.results[3] == 0.5


def test_rows_leave_in_epoch_order_once_each_has_its_result() -> None:
    book = EvaluationBook("me")
    for e in (1, 2, 3):
        book.close_epoch(e, {"epoch": e})
    book.record(2, 0.25)
    assert book.ready_rows() == [] and book.missing() == {1, 3}  # 1 holds the others back
    book.record(1, 0.5)
    assert [r["success_rate"] for r in book.ready_rows()] == [0.5, 0.25]
    assert book.late(epoch=4, lag=1) == [3] and book.late(epoch=4, lag=2) == []
    (last,) = book.ready_rows(final=True)  # the end: written without a result
    assert last["epoch"] == 3 and math.isnan(last["success_rate"]) and not book.pending


def test_metrics_csv_has_its_header_on_disk_before_any_row_and_after_a_crash(tmp_path) -> None:
    """The compose fault test killed the learner after its first checkpoint and before its
    first row: metrics.csv was empty (the header still in a buffer), and the resumed learner
    appended its rows under no header."""
    import csv

    from bher.learner.metrics import METRIC_COLUMNS, MetricsLog

    log = MetricsLog(tmp_path, tensorboard=False)
    assert (tmp_path / "metrics.csv").read_text().strip() == ",".join(METRIC_COLUMNS)
    (tmp_path / "metrics.csv").write_text("")  # what a kill -9 before the flush left
    resumed = MetricsLog(tmp_path, tensorboard=False, append=True)
    resumed.write({c: 1 for c in METRIC_COLUMNS})
    rows = list(csv.DictReader((tmp_path / "metrics.csv").read_text().splitlines()))
    assert len(rows) == 1 and rows[0]["epoch"] == "1"
    log.close()
    resumed.close()

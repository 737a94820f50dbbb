"""Each part of an epoch's row written where it is made (learner.csv, evaluations.csv) and
joined by epoch into metrics.csv; the evaluator plays the epochs it holds once training is
over, then exits."""

from __future__ import annotations

import csv
import math
import threading
import time

from bher.common.metrics import (
    EVALUATION_COLUMNS,
    EVALUATIONS_CSV,
    LEARNER_COLUMNS,
    LEARNER_CSV,
    METRIC_COLUMNS,
    CsvLog,
    MetricsLog,
    PartLog,
    join_metrics,
    keep_rows_through,
    read_metrics,
    read_rows,
)


def _learner_row(epoch: int, instance: str) -> dict:
    return {"epoch": epoch, "env_steps": 100 * epoch, "updates": 10 * epoch, "wall_s": 1.5,
            "critic_loss": 0.25, "instance": instance}


def _evaluation(epoch: int, rate: float, instance: str) -> dict:
    return {"epoch": epoch, "success_rate": rate, "version": 5 * epoch, "instance": instance,
            "eval_s": 0.5}


def test_rows_are_joined_by_epoch_and_learner_process(tmp_path) -> None:
    learner = PartLog(tmp_path, LEARNER_CSV, LEARNER_COLUMNS, tensorboard=False, append=False)
    evals = PartLog(tmp_path, EVALUATIONS_CSV, EVALUATION_COLUMNS, tensorboard=False)
    # an evaluation may come before the learner's row of its epoch (both sides run freely)
    evals.write(_evaluation(1, 0.25, "A"))
    assert read_metrics(tmp_path / "metrics.csv") == []
    for e in (1, 2, 3):
        learner.write(_learner_row(e, "A"))
    evals.write(_evaluation(3, 0.75, "A"))
    # epoch 2 of another learner process: training a restart undid, not this row's
    evals.write(_evaluation(2, 1.0, "B"))
    rows = read_metrics(tmp_path / "metrics.csv")
    assert [r["epoch"] for r in rows] == [1, 2, 3]
    assert rows[0]["success_rate"] == 0.25 and math.isnan(rows[1]["success_rate"])
    assert rows[2]["success_rate"] == 0.75 and rows[2]["env_steps"] == 300
    with (tmp_path / "metrics.csv").open() as fh:
        assert next(csv.reader(fh)) == METRIC_COLUMNS  # the columns bher train writes
    assert join_metrics(tmp_path) == 2  # rows with a success rate
    learner.close()
    evals.close()


def test_a_resumed_learner_s_rows_replace_those_after_its_checkpoint(tmp_path) -> None:
    """The learner (instance A) wrote epochs 1-3 and crashed with its checkpoint at epoch 2;
    the resumed process (B) drops row 3 and trains epoch 3 again: A's evaluation of epoch 3
    is not joined to B's row, B's is."""
    part = CsvLog(tmp_path / LEARNER_CSV, LEARNER_COLUMNS)
    for e in (1, 2, 3):
        part.write(_learner_row(e, "A"))
    part.close()
    evals = PartLog(tmp_path, EVALUATIONS_CSV, EVALUATION_COLUMNS, tensorboard=False)
    for e, rate in ((1, 0.1), (2, 0.2), (3, 0.3)):
        evals.write(_evaluation(e, rate, "A"))
    keep_rows_through(tmp_path / LEARNER_CSV, 2)
    assert [r["epoch"] for r in read_rows(tmp_path / LEARNER_CSV)] == ["1", "2"]
    resumed = PartLog(tmp_path, LEARNER_CSV, LEARNER_COLUMNS, tensorboard=False, append=True)
    resumed.write(_learner_row(3, "B"))
    assert [r["success_rate"] for r in read_metrics(tmp_path / "metrics.csv")][:2] == [0.1, 0.2]
    assert math.isnan(read_metrics(tmp_path / "metrics.csv")[2]["success_rate"])
    evals.write(_evaluation(3, 0.9, "B"))
    assert read_metrics(tmp_path / "metrics.csv")[2]["success_rate"] == 0.9
    resumed.close()
    evals.close()


def test_a_row_cut_short_by_a_crash_is_dropped_and_not_joined(tmp_path) -> None:
    part = CsvLog(tmp_path / LEARNER_CSV, LEARNER_COLUMNS)
    part.write(_learner_row(1, "A"))
    part.close()
    with (tmp_path / LEARNER_CSV).open("a") as fh:
        fh.write("2,200,20")  # a kill -9 in the middle of the write
    assert [r["epoch"] for r in read_rows(tmp_path / LEARNER_CSV)] == ["1"]
    join_metrics(tmp_path)
    assert [r["epoch"] for r in read_metrics(tmp_path / "metrics.csv")] == [1]
    again = CsvLog(tmp_path / LEARNER_CSV, LEARNER_COLUMNS, append=True)  # repaired first
    again.write(_learner_row(2, "A"))
    again.close()
    assert [r["epoch"] for r in read_rows(tmp_path / LEARNER_CSV)] == ["1", "2"]


def test_metrics_csv_is_never_seen_half_written(tmp_path) -> None:
    """Two writers join at once (the learner and the evaluator) while a reader reads: every
    read sees a whole file, header first, rows in epoch order."""
    learner = PartLog(tmp_path, LEARNER_CSV, LEARNER_COLUMNS, tensorboard=False, append=False)
    evals = PartLog(tmp_path, EVALUATIONS_CSV, EVALUATION_COLUMNS, tensorboard=False)
    learner.write(_learner_row(1, "A"))
    done, bad = threading.Event(), []

    def read() -> None:
        while not done.is_set():
            text = (tmp_path / "metrics.csv").read_text()
            lines = text.splitlines()
            if not text.endswith("\n") or lines[0] != ",".join(METRIC_COLUMNS):
                bad.append(text)
            epochs = [int(line.split(",", 1)[0]) for line in lines[1:]]
            if epochs != sorted(epochs):
                bad.append(text)

    reader = threading.Thread(target=read)
    reader.start()
    writers = [threading.Thread(target=lambda: [learner.write(_learner_row(e, "A"))
                                                for e in range(2, 60)]),
               threading.Thread(target=lambda: [evals.write(_evaluation(e, 0.5, "A"))
                                                for e in range(1, 60)])]
    for w in writers:
        w.start()
    for w in writers:
        w.join()
    done.set()
    reader.join()
    assert not bad
    rows = read_metrics(tmp_path / "metrics.csv")
    assert len(rows) == 59 and all(r["success_rate"] == 0.5 for r in rows)
    learner.close()
    evals.close()


def test_metrics_csv_has_its_header_on_disk_before_any_row_and_after_a_crash(tmp_path) -> None:
    """The compose fault test killed the learner after its first checkpoint and before its
    first row: metrics.csv was empty (the header still in a buffer), and the resumed learner
    appended its rows under no header."""
    log = MetricsLog(tmp_path, tensorboard=False)
    assert (tmp_path / "metrics.csv").read_text().strip() == ",".join(METRIC_COLUMNS)
    (tmp_path / "metrics.csv").write_text("")  # what a kill -9 before the flush left
    resumed = MetricsLog(tmp_path, tensorboard=False, append=True)
    resumed.write({c: 1 for c in METRIC_COLUMNS})
    rows = list(csv.DictReader((tmp_path / "metrics.csv").read_text().splitlines()))
    assert len(rows) == 1 and rows[0]["epoch"] == "1"
    log.close()
    resumed.close()


def test_the_evaluator_plays_the_epochs_it_holds_after_the_stop_then_exits(client,
                                                                           tmp_path) -> None:
    """Training is over (the learner's stop word) while the evaluator still holds the weights
    of two epochs: it evaluates both, writes them where it is, and its loop returns."""
    import torch

    from bher.actor.service import EvaluatorService
    from bher.common.bus import session as bus
    from bher.common.bus.keys import Keys
    from bher.common.bus.messages import encode_control, encode_weights
    from bher.common.config.settings import build_config, with_derived
    from bher.common.envs.registry import spec_for
    from bher.learner.ddpg import MultiHeadDDPG

    keys = Keys("evals")
    spec = spec_for("Point2DLargeEnv")
    cfg = with_derived(build_config("Point2DLargeEnv", overrides={
        "agent": {"heads": 2, "hidden": 16}, "n_test_rollouts": 1}), spec.horizon)
    torch.manual_seed(0)
    agent = MultiHeadDDPG(spec, cfg.agent, gamma=cfg.agent.gamma)
    evaluator = EvaluatorService(cfg, spec, client(), keys, tmp_path, tensorboard=False)
    s = client()
    pub, control = bus.publisher(s, keys.policy_weights), bus.publisher(s, keys.control)
    try:
        time.sleep(0.3)  # the evaluator's subscription reaches the router
        for epoch in (1, 2):
            pub.put(encode_weights("policy", 5 * epoch, epoch, agent.actor_state(),
                                   agent.norm_state(), "L"))
        control.put(encode_control("stop"))
        result: list[BaseException] = []
        loop = threading.Thread(target=lambda: _run(evaluator, result))
        loop.start()
        loop.join(timeout=60)
        assert not loop.is_alive(), "the evaluator did not exit after the stop"
        assert not result
    finally:
        bus.undeclare_all([pub, control])
        evaluator.close()
    rows = read_rows(tmp_path / EVALUATIONS_CSV)
    assert [(r["epoch"], r["version"], r["instance"]) for r in rows] == [
        ("1", "5", "L"), ("2", "10", "L")]
    assert all(0.0 <= float(r["success_rate"]) <= 1.0 for r in rows)


def test_an_evaluator_that_missed_the_stop_leaves_after_the_run_s_last_epoch(client,
                                                                             tmp_path) -> None:
    """No stop word reaches it (it was reconnecting when it went out): once it has played the
    run's last epoch it exits anyway, so that `docker compose up`, which waits for it, ends."""
    import torch

    from bher.actor.service import EvaluatorService
    from bher.common.bus import session as bus
    from bher.common.bus.keys import Keys
    from bher.common.bus.messages import encode_weights
    from bher.common.config.settings import build_config, with_derived
    from bher.common.envs.registry import spec_for
    from bher.learner.ddpg import MultiHeadDDPG

    keys = Keys("nostop")
    spec = spec_for("Point2DLargeEnv")
    cfg = with_derived(build_config("Point2DLargeEnv", overrides={
        "agent": {"heads": 2, "hidden": 16}, "n_test_rollouts": 1, "epochs": 2}), spec.horizon)
    torch.manual_seed(0)
    agent = MultiHeadDDPG(spec, cfg.agent, gamma=cfg.agent.gamma)
    evaluator = EvaluatorService(cfg, spec, client(), keys, tmp_path, tensorboard=False)
    pub = bus.publisher(client(), keys.policy_weights)
    errors: list[BaseException] = []
    loop = threading.Thread(target=lambda: _run(evaluator, errors))
    try:
        time.sleep(0.3)
        loop.start()
        pub.put(encode_weights("policy", 5, 1, agent.actor_state(), agent.norm_state(), "L"))
        time.sleep(1.0)
        assert loop.is_alive(), "the evaluator left before the run's last epoch"
        pub.put(encode_weights("policy", 10, 2, agent.actor_state(), agent.norm_state(), "L"))
        loop.join(timeout=60)
        assert not loop.is_alive() and not errors, errors
    finally:
        bus.undeclare_all([pub])
        evaluator.close()
    assert [r["epoch"] for r in read_rows(tmp_path / EVALUATIONS_CSV)] == ["1", "2"]


def _run(evaluator, errors: list) -> None:
    try:
        evaluator.run(threading.Event())
    except BaseException as exc:  # noqa: BLE001 - reported to the test's thread
        errors.append(exc)

"""`bher experiment` runs and resumes a grid; `bher plot` draws it and tabulates it."""

from bher.common.app.cli import main

SMALL = ["--epochs", "1", "--n-test-rollouts", "1", "--agent.hidden", "16", "--heads", "2",
         "--n-batches", "1"]


def test_grid_runs_resumes_and_plots(tmp_path, capsys) -> None:
    out = tmp_path / "grid"
    args = ["experiment", "--env", "Point2DLargeEnv", "--variants", "bher,her", "--seeds", "2",
            "--jobs", "2", "--out", str(out), *SMALL]
    assert main(args) == 0
    done = sorted(p.parent.relative_to(out).as_posix() for p in out.rglob("DONE"))
    assert done == ["Point2DLargeEnv/bher/seed0", "Point2DLargeEnv/bher/seed1",
                    "Point2DLargeEnv/her/seed0", "Point2DLargeEnv/her/seed1"]
    # an interrupted grid: one run lost its marker, and only it runs again
    (out / "Point2DLargeEnv/her/seed1/DONE").unlink()
    stamp = (out / "Point2DLargeEnv/bher/seed0/metrics.csv").stat().st_mtime_ns
    capsys.readouterr()
    assert main(args) == 0
    assert "3 already done, 1 to go" in capsys.readouterr().out
    assert (out / "Point2DLargeEnv/bher/seed0/metrics.csv").stat().st_mtime_ns == stamp
    assert main(["plot", str(out)]) == 0
    text = capsys.readouterr().out
    assert "| Point2DLargeEnv | bher | 2 |" in text and "| Point2DLargeEnv | her | 2 |" in text
    assert (out / "success.png").stat().st_size > 1000
    assert main(["plot", "--variance", str(out), "--out", str(tmp_path / "v.png")]) == 0
    assert (tmp_path / "v.png").stat().st_size > 1000


def test_bad_grid_options_fail_before_running(tmp_path, capsys) -> None:
    out = tmp_path / "g"
    assert main(["experiment", "--env", "Point2DLargeEnv", "--variants", "bher,nope",
                 "--out", str(out)]) == 2
    assert "nope" in capsys.readouterr().err and not out.exists()
    assert main(["plot", str(tmp_path)]) == 2

"""`bher experiment` runs and resumes a grid; `bher plot` draws it and tabulates it."""

import pytest

from bher.app.cli import main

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


def test_grid_of_the_distributed_service(tmp_path) -> None:
    """--runner run: each cell is a `bher run` (its own flags accepted), resumable alike."""
    out = tmp_path / "grid"
    args = ["experiment", "--env", "Point2DLargeEnv", "--variants", "bher", "--seeds", "1",
            "--runner", "run", "--out", str(out), "--actors", "1", "--sync", *SMALL]
    assert main(args) == 0
    run = out / "Point2DLargeEnv/bher/seed0"
    assert (run / "DONE").exists() and (run / "run.log").exists()
    lines = (run / "metrics.csv").read_text().splitlines()
    assert len(lines) == 2 and lines[1].startswith("1,")
    assert (run / "logs").is_dir()  # written by bher run's launcher, not bher train


def test_run_flags_are_refused_for_the_train_runner(tmp_path, capsys) -> None:
    out = tmp_path / "g"
    with pytest.raises(SystemExit) as exc:  # tyro's own usage error
        main(["experiment", "--env", "Point2DLargeEnv", "--out", str(out), "--actors", "2"])
    assert exc.value.code == 2
    said = capsys.readouterr()
    assert "--actors" in said.out + said.err and not out.exists()


def test_slurm_dry_run_prints_the_job_array(tmp_path, capsys) -> None:
    out = tmp_path / "grid"
    (out / "Point2DLargeEnv/her/seed0").mkdir(parents=True)
    (out / "Point2DLargeEnv/her/seed0/DONE").write_text("1 s\n")
    assert main(["experiment", "--env", "Point2DLargeEnv", "--variants", "bher,her",
                 "--seeds", "2", "--out", str(out), "--launcher", "slurm", "--dry-run",
                 "--slurm.partition", "cpu", "--slurm.time", "30", "--slurm.gpus-per-node", "1",
                 *SMALL]) == 0
    text = capsys.readouterr().out
    assert "job array of 3 tasks" in text and "1 already done" in text
    for want in ("slurm_partition=cpu", "timeout_min=30", "gpus_per_node=1", "cpus_per_task=2"):
        assert want in text
    tasks = [line for line in text.splitlines() if line.startswith("  [")]
    assert len(tasks) == 3 and all("--epochs 1" in t for t in tasks)
    assert not any(" Point2DLargeEnv her seed 0:" in t for t in tasks)
    assert not (out / "slurm").exists() and not (out / "Point2DLargeEnv/bher").exists()
    assert main(["experiment", "--env", "Point2DLargeEnv", "--out", str(out),
                 "--launcher", "slurm", "--slurm.time", "0", "--dry-run"]) == 2
    assert "--slurm.time" in capsys.readouterr().err


def test_slurm_array_through_submitits_local_executor(tmp_path) -> None:
    """The Slurm launcher's submission, on submitit's local executor: each cell an array task
    that writes DONE, and a resubmission that runs only the cell that lost it."""
    from bher.app.experiment import SlurmOptions, grid, run_slurm

    out = tmp_path / "grid"
    runs = grid(["Point2DLargeEnv"], ["bher", "her"], 1, out)
    opts = SlurmOptions(time=10, cpus_per_task=1, mem_gb=1, wait=True)
    counts = run_slurm(runs, SMALL, "train", opts, out / "slurm", cluster="local")
    assert counts == {"kept": 0, "done": 2, "failed": 0, "submitted": 2}
    for r in runs:
        assert (r.out / "DONE").exists() and (r.out / "train.log").exists()
        assert len((r.out / "metrics.csv").read_text().splitlines()) == 2
    assert any((out / "slurm").iterdir())  # submitit's job files
    (runs[1].out / "DONE").unlink()
    stamp = (runs[0].out / "metrics.csv").stat().st_mtime_ns
    counts = run_slurm(runs, SMALL, "train", opts, out / "slurm", cluster="local")
    assert counts == {"kept": 1, "done": 1, "failed": 0, "submitted": 1}
    assert (runs[0].out / "metrics.csv").stat().st_mtime_ns == stamp
    # a failing cell is reported, and gets no DONE
    bad = grid(["Point2DLargeEnv"], ["bher"], 1, tmp_path / "bad")
    counts = run_slurm(bad, [*SMALL, "--agent.update", "nope"], "train", opts,
                       tmp_path / "bad" / "slurm", cluster="local")
    assert counts["failed"] == 1 and not (bad[0].out / "DONE").exists()


def test_an_interrupted_cell_starts_again_from_an_empty_directory(tmp_path) -> None:
    """A `bher run` cell killed mid-run leaves its replay's episode log behind; rerun in the
    same directory, the new run's replay restored it and the fresh learner's epoch 1 counted
    the old run's 39 600 env steps (seen in a SawyerReach grid). A finished cell is kept."""
    import sys

    from bher.app.experiment import DONE, run_cell

    cell = tmp_path / "Reacher" / "bher" / "seed0"
    (cell / "replay" / "log").mkdir(parents=True)
    (cell / "replay" / "log" / "seg-00000000.log").write_bytes(b"old episodes")
    probe = [sys.executable, "-c", f"import os; print(sorted(os.listdir({str(cell)!r})))"]
    assert run_cell(probe, str(cell), "run") == 0
    assert (cell / "run.log").read_text().strip() == "['run.log']"  # nothing else survived
    assert (cell / DONE).exists()
    (cell / "kept").write_text("x")
    assert run_cell([sys.executable, "-c", "raise SystemExit(3)"], str(cell), "run") == 0
    assert (cell / "kept").exists()  # DONE: not run, not cleared

"""`bher train`: the run directory it writes, and same seed, same numbers."""

import csv
import subprocess
import sys
import tomllib

import torch

from bher.app.cli import main

SMALL = ["--env", "Point2DLargeEnv", "--epochs", "2", "--heads", "3", "--n-test-rollouts", "2",
         "--agent.hidden", "32", "--no-progress"]


def _rows(path) -> list[dict[str, str]]:
    with open(path) as fh:
        return list(csv.DictReader(fh))


def test_train_writes_run_directory_and_is_deterministic(tmp_path) -> None:
    assert main(["train", *SMALL, "--seed", "3", "--out", str(tmp_path / "a")]) == 0
    assert main(["train", *SMALL, "--seed", "3", "--out", str(tmp_path / "b")]) == 0
    a, b = _rows(tmp_path / "a" / "metrics.csv"), _rows(tmp_path / "b" / "metrics.csv")
    assert len(a) == 2
    for col in ("epoch", "env_steps", "updates", "success_rate", "wall_s"):
        assert col in a[0]
    timing = {"wall_s", "env_steps_per_s", "updates_per_s"}
    for ra, rb in zip(a, b, strict=True):
        assert {k: v for k, v in ra.items() if k not in timing} == \
               {k: v for k, v in rb.items() if k not in timing}
    # random_init: 20 // 3 rounds of 3 random episodes, then 2 epochs x 1 cycle x 3 episodes
    assert a[-1]["env_steps"] == str((20 // 3 * 3 + 2 * 1 * 3) * 50) and a[-1]["updates"] == "10"
    cfg = tomllib.loads((tmp_path / "a" / "config.toml").read_text())
    assert cfg["agent"]["heads"] == 3 and cfg["agent"]["gamma"] == 0.98
    assert cfg["replay"]["her_buffer_size"] == 64 * 5 * 3 and "torch" in cfg["versions"]
    ckpt = torch.load(tmp_path / "a" / "checkpoint.pt", weights_only=True)
    assert ckpt["agent"]["updates"] == 10
    # another seed gives other numbers
    assert main(["train", *SMALL, "--seed", "4", "--out", str(tmp_path / "c")]) == 0
    c = _rows(tmp_path / "c" / "metrics.csv")
    assert [r["critic_loss"] for r in c] != [r["critic_loss"] for r in a]


def test_bad_option_is_a_clear_error(capsys) -> None:
    assert main(["train", "--env", "Point2DLargeEnv", "--heads", "0"]) == 2
    assert "agent.heads must be >= 1" in capsys.readouterr().err


def test_console_script_help() -> None:
    out = subprocess.run([sys.executable, "-m", "bher.app.cli", "train", "--help"],
                         capture_output=True, text=True, check=True).stdout
    assert "--priority" in out and "paper eq. 2" in out and "--heads" in out


def test_unknown_environment_is_a_clear_error(capsys, tmp_path) -> None:
    assert main(["train", "--env", "NoSuchEnv-v0", "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err
    assert "NoSuchEnv-v0" in err and "FetchReach" in err
    assert not (tmp_path / "x").exists()


def test_precision_note_only_for_float32_robotics_runs_on_amx_cpus() -> None:
    from bher.app.cli import precision_note

    amx = {"avx512f", "amx_tile", "amx_bf16"}
    assert precision_note("float32", "cpu", 256, amx) is not None
    assert "--agent.precision bfloat16" in str(precision_note("float32", "cpu", 256, amx))
    assert precision_note("bfloat16", "cpu", 256, amx) is None
    assert precision_note("float32", "cuda", 256, amx) is None
    assert precision_note("float32", "cpu", 64, amx) is None  # goal-reaching presets
    assert precision_note("float32", "cpu", 256, {"avx512f"}) is None


def test_cpu_flags_reads_this_machine() -> None:
    import platform

    from bher.common.nets.device import cpu_flags

    flags = cpu_flags()
    assert isinstance(flags, set)
    if sys.platform == "linux" and platform.machine() == "x86_64":
        assert "sse2" in flags  # every x86-64 CPU has it

"""A run directory's record: config.toml, written once per run by whichever runner starts it.

It holds the resolved configuration, the library versions, and the commit of the code that ran
with a flag for uncommitted changes, so that a result can be traced to the code behind it.
"""

from __future__ import annotations

import os
import subprocess
from pathlib import Path
from typing import Any

from bher.common.config.settings import TrainConfig, save_toml
from bher.common.streams import library_versions

COMMIT_ENV = "BHER_COMMIT"
"""Where the code is no git checkout (an image, a wheel): the commit it was built from."""


def code_revision(source: Path | None = None) -> dict[str, Any]:
    """{"commit": sha or "unknown", "dirty": bool}, from git in the checkout that holds this
    package (an editable install), else from $BHER_COMMIT."""
    source = source or Path(__file__).resolve().parent
    try:
        def git(*args: str) -> str:
            return subprocess.run(["git", "-C", str(source), *args], capture_output=True,
                                  text=True, check=True, timeout=10).stdout.strip()

        commit = git("rev-parse", "HEAD")
        # tracked files only: a run directory inside the checkout is not a change to the code
        dirty = bool(git("status", "--porcelain", "--untracked-files=no"))
        return {"commit": commit, "dirty": dirty}
    except (OSError, subprocess.SubprocessError):
        given = os.environ.get(COMMIT_ENV, "").strip()
        return {"commit": given or "unknown", "dirty": False}


def prepare_run_dir(cfg: TrainConfig, run_dir: Path, *, keep: bool = False) -> Path:
    """Create `run_dir` and write its config.toml (with `keep`, an existing one stays: a
    resumed run, or a process of a run whose launcher wrote it). Returns config.toml's path."""
    run_dir.mkdir(parents=True, exist_ok=True)
    path = run_dir / "config.toml"
    if not (keep and path.exists()):
        save_toml(cfg, path, {"versions": library_versions(), "code": code_revision()})
    return path

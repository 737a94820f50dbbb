"""Helpers the process-level tests share: waiting for a condition, stopping processes."""

from __future__ import annotations

import subprocess
import time
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any


class LoggedProcs:
    """Processes a test starts, each writing LOG_DIR/<name>.log; subclasses start them."""

    def __init__(self, log_dir: Path) -> None:
        self.log_dir = log_dir
        self.procs: dict[str, subprocess.Popen] = {}

    def log(self, name: str) -> str:
        return (self.log_dir / f"{name}.log").read_text(errors="replace")

    def logs(self) -> str:
        return "\n".join(f"--- {n} (rc {p.poll()}) ---\n{self.log(n)[-1500:]}"
                         for n, p in self.procs.items())

    def wait_log(self, name: str, text: str, timeout: float) -> None:
        end = time.monotonic() + timeout
        while text not in self.log(name):
            if self.procs[name].poll() is not None or time.monotonic() > end:
                raise AssertionError(f"{name}: no {text!r}\n{self.logs()}")
            time.sleep(0.1)


def wait_for(pred: Callable[[], Any], timeout: float, what: str) -> Any:
    """Poll `pred` until it returns something truthy (returned), or fail after `timeout`."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        value = pred()
        if value:
            return value
        time.sleep(0.3)
    raise AssertionError(f"timed out waiting for {what}")


def stop_processes(procs: Iterable[subprocess.Popen], grace: float = 15.0) -> None:
    """SIGTERM all that still run, wait up to `grace` seconds in all, then SIGKILL."""
    procs = list(procs)
    for p in procs:
        if p.poll() is None:
            p.terminate()
    end = time.monotonic() + grace
    for p in procs:
        try:
            p.wait(timeout=max(0.1, end - time.monotonic()))
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()

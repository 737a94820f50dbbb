"""Helpers the process-level tests share: waiting for a condition, stopping processes."""

from __future__ import annotations

import subprocess
import time
from collections.abc import Callable, Iterable
from typing import Any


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

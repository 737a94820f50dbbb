"""Timing of a method's calls, shared by the benches."""

from __future__ import annotations

import collections
import functools
import time
from collections.abc import Callable
from typing import Any


def time_calls(obj: Any, name: str, key: str, totals: collections.Counter) -> Callable[[], None]:
    """Replace obj.name with a wrapper that adds each call's seconds to totals[key]; returns
    what puts the original back."""
    f: Callable[..., Any] = getattr(obj, name)

    @functools.wraps(f)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        t0 = time.perf_counter()
        try:
            return f(*args, **kwargs)
        finally:
            totals[key] += time.perf_counter() - t0

    setattr(obj, name, wrapper)
    return lambda: setattr(obj, name, f)

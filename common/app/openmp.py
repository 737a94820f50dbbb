"""OpenMP's idle-spin setting for the processes `bher` starts, made before torch loads.

torch's CPU kernels run on libgomp's thread team. Between two parallel regions each idle
thread spins GOMP_SPINCOUNT times before it sleeps (300 000 by default, about a millisecond).
While another busy process shares the cores, a spinning thread holds a core that the thread
it waits for needs. On a 2-core machine, two `bher train` runs at once each took 8x as long
per HandReach epoch as one alone (928 s against 116 s; bench_epoch, docs/benchmarks.md).
With 10 000 spins, a run alone took the same time and two at once 2.7x.
"""

from __future__ import annotations

import os
import sys
from collections.abc import MutableMapping

SPINCOUNT = "10000"


def default_openmp_spin(environ: MutableMapping[str, str] = os.environ) -> bool:
    """Set GOMP_SPINCOUNT to SPINCOUNT unless it is set already (a user's value wins).

    libgomp reads it once, when torch first loads the library, so this must run before torch
    is imported; it returns whether torch was still unloaded, i.e. whether the setting
    applies to this process (child processes inherit it either way)."""
    environ.setdefault("GOMP_SPINCOUNT", SPINCOUNT)
    return "torch" not in sys.modules

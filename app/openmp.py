"""OpenMP's idle-spin setting for the processes the `bher` command starts, made before torch
loads.

torch's CPU kernels run on libgomp's thread team. Between two parallel regions each idle
thread spins GOMP_SPINCOUNT times before it sleeps (300 000 by default, a few milliseconds).
While another busy process shares the cores, a spinning thread holds a core that the thread
it waits for needs, so runs that share a machine each run several times slower than alone.
10 000 spins keep most of the spin's gain for a run alone and cost a shared machine far less
(docs/benchmarks.md has the figures).
"""

from __future__ import annotations

import os
from collections.abc import MutableMapping

SPINCOUNT = "10000"


def default_openmp_spin(environ: MutableMapping[str, str] = os.environ) -> None:
    """Set GOMP_SPINCOUNT to SPINCOUNT unless the user chose how idle threads wait (with
    GOMP_SPINCOUNT or OMP_WAIT_POLICY: an explicit spin count would override the policy).

    libgomp reads it once, when torch first loads the library, so this must run before torch
    is imported; child processes inherit it."""
    if "GOMP_SPINCOUNT" not in environ and "OMP_WAIT_POLICY" not in environ:
        environ["GOMP_SPINCOUNT"] = SPINCOUNT

"""Which cores a process runs on (`--cpus` on every bher-* process, `bher run --learner-cpus`):
the learner's update loop on cores no other process takes (docs/scaling.md, the learner on a
core of its own). Nothing heavy is imported here: bher-router uses it too."""

from __future__ import annotations

import os


def check_cpus(cpus: tuple[int, ...] | set[int], what: str = "--cpus") -> set[int]:
    """The cores as a set, or a ValueError that says which one this machine does not have."""
    if not hasattr(os, "sched_setaffinity"):
        raise ValueError(f"{what} needs Linux (sched_setaffinity)")
    have = os.cpu_count() or 1
    bad = sorted(c for c in cpus if not 0 <= c < have)
    if bad:
        raise ValueError(f"{what}: no core {', '.join(map(str, bad))} on this machine "
                         f"(it has 0-{have - 1})")
    return set(cpus)


def split_cpus(learner_cpus: tuple[int, ...] | set[int]) -> tuple[set[int], set[int]]:
    """`bher run --learner-cpus`: the learner's cores and the others', or a ValueError where a
    core is missing or none is left for the rest."""
    mine = check_cpus(learner_cpus, "--learner-cpus")
    others = set(range(os.cpu_count() or 1)) - mine
    if not others:
        raise ValueError(f"--learner-cpus must leave at least one of the {os.cpu_count()} "
                         "cores for the replay, the actors, the evaluator and the router")
    return mine, others


def pin_to_cpus(cpus: set[int]) -> None:
    """Every thread of this process on `cpus` (the threads and processes it starts later
    inherit it): the kernel sets a thread's affinity, not a process's, and Zenoh's runtime
    or a launcher's helpers may have started threads already. OSError where the kernel
    refuses the cores (a cgroup's cpuset without them)."""
    try:
        tids = [int(t) for t in os.listdir("/proc/self/task")]
    except OSError:  # no /proc: this thread, and what it starts from now on
        tids = [0]
    for tid in tids:
        try:
            os.sched_setaffinity(tid, cpus)
        except ProcessLookupError:  # a thread that ended meanwhile
            pass

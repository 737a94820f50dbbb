"""A rollout's environments stepped in lock-step: in this process, or spread over worker
processes so that the simulators run on several cores at once.

`LocalEnvs` steps a list of environments here. `WorkerEnvs` makes the same environments in
`workers` child processes (each a contiguous share of the rows), optionally keeping the first
`here` rows in this process, and steps them all at once: a step sends every worker its rows'
actions, steps the rows kept here meanwhile, then collects the workers' observations. Both
give the same numbers for the same seeds and actions. Messages between this process and its
workers are raw float32 / JSON bytes over a socket pair, never pickles.

`env_batch(..., workers=n)` spreads the rows over n processes: this one and n - 1 workers.
Keeping a share here matters on a virtual machine: a process that sleeps through a whole
step (as the caller does while only workers step) takes up to ~0.5 ms to wake here, more
than a FetchReach step.
"""

from __future__ import annotations

import json
import signal
import socket
import subprocess
import sys
from collections.abc import Callable, Sequence
from multiprocessing.connection import Connection
from typing import Protocol

import numpy as np

from bher.common.envs.base import DEFAULT_T, GoalEnv
from bher.common.envs.registry import make_env

_READY, _ERROR, _RESET, _STEP, _CLOSE = b"K", b"E", b"R", b"S", b"C"


class EnvBatch(Protocol):
    """n environments of one kind, stepped together (what `Rollouts` steps)."""

    size: int
    max_episode_steps: int

    def reset_all(self, seeds: Sequence[int | None], o: np.ndarray, ag: np.ndarray,
                  g: np.ndarray) -> None:
        """Reset every environment (row i with seeds[i]); write observation, achieved and
        desired goal of row i into o[i], ag[i], g[i]."""
        ...

    def step_all(self, actions: np.ndarray, o: np.ndarray, ag: np.ndarray,
                 success: np.ndarray) -> None:
        """Step row i with actions[i]; write its observation, achieved goal and is_success
        into o[i], ag[i], success[i]."""
        ...

    def close(self) -> None: ...


class LocalEnvs:
    """The environments in this process."""

    def __init__(self, envs: Sequence[GoalEnv]) -> None:
        if not envs:
            raise ValueError("no environments")
        self.envs = list(envs)
        self.size = len(self.envs)
        self.max_episode_steps = self.envs[0].max_episode_steps

    def reset_all(self, seeds: Sequence[int | None], o: np.ndarray, ag: np.ndarray,
                  g: np.ndarray) -> None:
        for i, (env, seed) in enumerate(zip(self.envs, seeds, strict=True)):
            ob = env.reset(seed=seed)
            o[i], ag[i], g[i] = ob["observation"], ob["achieved_goal"], ob["desired_goal"]

    def step_all(self, actions: np.ndarray, o: np.ndarray, ag: np.ndarray,
                 success: np.ndarray) -> None:
        for i, env in enumerate(self.envs):
            ob, _, _, _, info = env.step(actions[i])
            o[i], ag[i] = ob["observation"], ob["achieved_goal"]
            success[i] = info["is_success"]

    def close(self) -> None:
        for env in self.envs:
            env.close()


def _local(name: str, n: int, packages: str, max_episode_steps: int) -> LocalEnvs:
    envs: list[GoalEnv] = []
    try:
        for _ in range(n):
            envs.append(make_env(name, packages=packages, max_episode_steps=max_episode_steps))
    except BaseException:
        for env in envs:
            env.close()
        raise
    return LocalEnvs(envs)


def env_batch(name: str, size: int, workers: int = 1, packages: str = "",
              max_episode_steps: int = DEFAULT_T) -> LocalEnvs | WorkerEnvs:
    """`size` environments `name` (as `make_env` makes them) spread over `workers` processes
    (at most one per row): all in this process for 1; else the first share here and one share
    in each of `workers` - 1 worker processes."""
    workers = min(workers, size)
    if workers > 1:
        here = len(np.array_split(np.arange(size), workers)[0])
        return WorkerEnvs(name, size, workers - 1, packages, max_episode_steps, here=here)
    return _local(name, size, packages, max_episode_steps)


class EnvWorkerError(RuntimeError):
    """A worker process failed to make or step its environments, or exited."""


class WorkerEnvs:
    """`size` environments `name` (made as `make_env` makes them): rows [0, here) in this
    process, the others in `workers` processes.

    Each worker is `python -m bher.common.envs.batch`, started with the interpreter of this
    process and talking over a socket pair, so that nothing of the caller's main module is
    imported again (as multiprocessing's spawn would) and no process holding torch's
    threads is forked."""

    def __init__(self, name: str, size: int, workers: int, packages: str = "",
                 max_episode_steps: int = DEFAULT_T, here: int = 0) -> None:
        if not 0 <= here < size:
            raise ValueError(f"rows kept here must be in 0..{size - 1}, got {here}")
        if not 1 <= workers <= size - here:
            raise ValueError(f"env workers must be in 1..{size - here} (the rows), got {workers}")
        self.size, self.max_episode_steps = size, max_episode_steps
        self._here = here
        shares = np.array_split(np.arange(here, size), workers)
        self._rows = [(int(s[0]), int(s[-1]) + 1) for s in shares]
        self._conns: list[Connection] = []
        self._procs: list[subprocess.Popen] = []
        self._local: LocalEnvs | None = None
        self._broken = False  # an exchange failed part-way: replies would be out of step
        try:
            for lo, hi in self._rows:
                ours, theirs = socket.socketpair()
                with ours, theirs:
                    self._procs.append(subprocess.Popen(
                        [sys.executable, "-m", "bher.common.envs.batch", str(theirs.fileno()),
                         name, str(hi - lo), packages, str(max_episode_steps)],
                        pass_fds=[theirs.fileno()], stdin=subprocess.DEVNULL))
                    self._conns.append(Connection(ours.detach()))
            if here:  # made while the workers make theirs
                self._local = _local(name, here, packages, max_episode_steps)
            dims = {tuple(np.frombuffer(self._reply(i), np.int64)) for i in range(workers)}
            if self._local is not None:
                e = self._local.envs[0]
                dims.add((e.observation_dim, e.goal_dim, e.action_dim))
            if len(dims) != 1:
                raise EnvWorkerError(f"env workers report different dimensions: {dims}")
        except BaseException:
            self.close()
            raise
        (self._od, self._gd, self._ad), = dims

    @property
    def local_env(self) -> GoalEnv | None:
        """One of the environments kept in this process (None if every row is a worker's)."""
        return self._local.envs[0] if self._local is not None else None

    def _exited(self, i: int) -> EnvWorkerError:
        try:
            code = self._procs[i].wait(timeout=1)
        except subprocess.TimeoutExpired:
            code = None
        return EnvWorkerError(f"env worker {i} exited (code {code})")

    def _exchange(self, msgs: list[bytes], here: Callable[[LocalEnvs], None]) -> list[bytes]:
        """Send every worker its message, run `here` on the rows kept here meanwhile, then
        collect every reply. After a worker's failure part-way some replies stay unread and
        would answer the next call: the pool refuses further use instead. An error of the
        rows kept here is raised after the replies are read, so the workers stay in step."""
        if self._broken:
            raise EnvWorkerError("env workers unusable after an earlier error")
        self._broken = True
        for i, msg in enumerate(msgs):
            self._send(i, msg)
        local_error: Exception | None = None
        if self._local is not None:
            try:
                here(self._local)
            except Exception as exc:
                local_error = exc
        replies = [self._reply(i) for i in range(len(msgs))]
        self._broken = False
        if local_error is not None:
            raise local_error
        return replies

    def _send(self, i: int, msg: bytes) -> None:
        try:
            self._conns[i].send_bytes(msg)
        except OSError as exc:
            raise self._exited(i) from exc

    def _reply(self, i: int) -> bytes:
        try:
            msg = self._conns[i].recv_bytes()
        except (EOFError, OSError) as exc:
            raise self._exited(i) from exc
        if msg[:1] == _ERROR:
            raise EnvWorkerError(f"env worker {i}: {msg[1:].decode()}")
        return msg[1:]

    def _rows_of(self, reply: bytes, i: int, width: int) -> np.ndarray:
        lo, hi = self._rows[i]
        return np.frombuffer(reply, np.float32).reshape(hi - lo, width)

    def reset_all(self, seeds: Sequence[int | None], o: np.ndarray, ag: np.ndarray,
                  g: np.ndarray) -> None:
        if len(seeds) != self.size:
            raise ValueError(f"{len(seeds)} seeds for {self.size} environments")
        h = self._here
        replies = self._exchange([_RESET + json.dumps(list(seeds[lo:hi])).encode()
                                  for lo, hi in self._rows],
                                 lambda envs: envs.reset_all(seeds[:h], o[:h], ag[:h], g[:h]))
        od, gd = self._od, self._gd
        for i, (lo, hi) in enumerate(self._rows):
            rows = self._rows_of(replies[i], i, od + 2 * gd)
            o[lo:hi], ag[lo:hi], g[lo:hi] = rows[:, :od], rows[:, od:od + gd], rows[:, od + gd:]

    def step_all(self, actions: np.ndarray, o: np.ndarray, ag: np.ndarray,
                 success: np.ndarray) -> None:
        actions = np.ascontiguousarray(actions, np.float32)
        if actions.shape != (self.size, self._ad):
            raise ValueError(f"actions of shape {actions.shape}, expected {(self.size, self._ad)}")
        h = self._here
        replies = self._exchange(
            [_STEP + actions[lo:hi].tobytes() for lo, hi in self._rows],
            lambda envs: envs.step_all(actions[:h], o[:h], ag[:h], success[:h]))
        od, gd = self._od, self._gd
        for i, (lo, hi) in enumerate(self._rows):
            rows = self._rows_of(replies[i], i, od + gd + 1)
            o[lo:hi], ag[lo:hi], success[lo:hi] = rows[:, :od], rows[:, od:od + gd], rows[:, -1]

    def close(self) -> None:
        for conn in self._conns:
            try:
                conn.send_bytes(_CLOSE)
            except OSError:
                pass
        for proc in self._procs:
            try:
                proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(timeout=5)
        for conn in self._conns:
            conn.close()
        self._conns, self._procs = [], []
        if self._local is not None:
            self._local.close()
            self._local = None


def _serve(conn: Connection, name: str, n: int, packages: str, max_episode_steps: int) -> None:
    """A worker's loop: make n environments, then answer reset/step messages until close."""
    # Ctrl-C reaches the terminal's whole process group: the parent ends this worker (close
    # message or end of file), so the worker does not print a traceback of its own.
    signal.signal(signal.SIGINT, signal.SIG_IGN)

    def error(exc: Exception) -> None:
        try:
            conn.send_bytes(_ERROR + f"{type(exc).__name__}: {exc}".encode())
        except OSError:
            pass  # the parent is gone; the next receive ends the loop

    try:
        envs = _local(name, n, packages, max_episode_steps)
    except Exception as exc:
        error(exc)
        return
    e = envs.envs[0]
    od, gd, ad = e.observation_dim, e.goal_dim, e.action_dim
    conn.send_bytes(_READY + np.array([od, gd, ad], np.int64).tobytes())
    # one reply buffer; LocalEnvs writes the rows' observations into its column views
    out = np.empty((n, od + gd + gd), np.float32)
    o, ag, g, success = out[:, :od], out[:, od:od + gd], out[:, od + gd:], out[:, od + gd]
    while True:
        try:
            msg = conn.recv_bytes()
        except (EOFError, OSError):
            break  # the parent is gone
        kind, body = msg[:1], msg[1:]
        if kind == _CLOSE:
            break
        try:
            if kind == _RESET:
                envs.reset_all(json.loads(body), o, ag, g)
                conn.send_bytes(_READY + out.tobytes())
            elif kind == _STEP:
                envs.step_all(np.frombuffer(body, np.float32).reshape(n, ad).copy(), o, ag,
                              success)
                conn.send_bytes(_READY + out[:, :od + gd + 1].tobytes())
            else:
                raise ValueError(f"unknown message {kind!r}")
        except Exception as exc:
            error(exc)
    envs.close()


if __name__ == "__main__":  # a worker: fd name rows packages max_episode_steps
    fd, env_name, rows, env_packages, steps = sys.argv[1:6]
    _serve(Connection(int(fd)), env_name, int(rows), env_packages, int(steps))

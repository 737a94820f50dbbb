"""A fork server for `bher run`'s children: one process imports their modules (torch, zenoh,
MuJoCo, gymnasium-robotics: about 1.5-2 s of CPU each) once, then forks every child from
itself, so that five children do not import the same libraries at once on a few cores.

The server forks before it opens any Zenoh session, starts any thread of its own or builds a
simulator, so a fork copies a process that holds no locks (the one thread the imports start,
OpenBLAS's pool, handles fork itself). Each child runs its module as `python -m` would
(`runpy`, `__main__`), in its own session, with its output in its log. The launcher holds a
`ServedProcess` for it, with the part of `subprocess.Popen`'s interface that it uses; exit codes
come back from the server, which is the children's parent. The server stops with the launcher
(parent-death signal) and the children stop with the server, as they did with the launcher.

Requests and replies are JSON lines on the server's stdin and stdout; nothing is pickled.
"""

from __future__ import annotations

import importlib
import json
import os
import runpy
import select
import signal
import subprocess
import sys
import time
import traceback
from pathlib import Path
from typing import Any

from bher.common.bus.parent import PARENT_ENV, watch_parent

READY_TIMEOUT_S = 120.0
"""How long the launcher waits for the server's imports before it gives up on it."""


class ForkServerError(RuntimeError):
    """The fork server is gone or answered something else than expected."""


# --- the server (its own process) -------------------------------------------------------------

def _exit_code(exc: SystemExit) -> int:
    if exc.code is None:
        return 0
    if isinstance(exc.code, int):
        return exc.code
    print(exc.code, file=sys.stderr)  # sys.exit("message"), as the interpreter does
    return 1


def set_process_name(name: str) -> None:
    """The name `ps -o comm`, top and pgrep (without -f) show, on Linux (15 bytes kept)."""
    if sys.platform.startswith("linux"):
        import ctypes

        pr_set_name = 15
        ctypes.CDLL(None).prctl(pr_set_name, name.encode()[:15], 0, 0, 0)


def _run_child(module: str, args: list[str], log: str, server_pid: int,
               close_fds: list[int], env: dict[str, str]) -> int:
    """In the forked child: become what `python -m module args` with output to `log` would be
    and run it; returns its exit code, which the caller raises as SystemExit so that this
    interpreter ends as any would (atexit handlers, non-daemon threads joined, stdio flushed)."""
    code = 1
    try:
        os.setsid()  # as start_new_session: Ctrl-C reaches the launcher only
        signal.signal(signal.SIGINT, signal.default_int_handler)  # a fresh interpreter's
        for sig in (signal.SIGTERM, signal.SIGCHLD):
            signal.signal(sig, signal.SIG_DFL)
        out = os.open(log, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
        null = os.open(os.devnull, os.O_RDONLY)
        os.dup2(null, 0)  # replaces the server's request pipe (its stdin)
        os.dup2(out, 1)
        os.dup2(out, 2)
        for fd in {out, null, *close_fds} - {0, 1, 2}:
            os.close(fd)
        os.environ.update(env)  # what this child's request adds to the server's environment
        os.environ[PARENT_ENV] = str(server_pid)  # watch_parent: stop when the server dies
        # its command line stays the server's (which names the run); its name says what it is
        set_process_name("bher-" + module.removeprefix("bher.").split(".")[0])
        sys.argv = [module, *args]
        # the preloaded copy goes: `python -m` runs a module once, as __main__ (its imports stay)
        sys.modules.pop(module, None)
        runpy.run_module(module, run_name="__main__", alter_sys=True)
        code = 0
    except SystemExit as exc:
        code = _exit_code(exc)
    except BaseException:  # noqa: BLE001 - whatever it was, it goes to the child's log
        traceback.print_exc()
        code = 1
    return code


def _reply(out: int, message: dict[str, Any]) -> None:
    data = (json.dumps(message) + "\n").encode()
    while data:
        data = data[os.write(out, data):]


def serve(argv: list[str]) -> int:
    """The server's loop: import the modules named in argv (after an optional `--label TEXT`,
    which only marks its command line), say ready, then fork a child per request and report
    each child's exit, until stdin closes."""
    modules = argv[2:] if argv[:1] == ["--label"] else argv
    set_process_name("bher-forkserver")
    watch_parent()  # the launcher died: stop (and so do the children, with us)
    requests, replies = 0, os.dup(1)
    os.dup2(2, 1)  # whatever the imports print goes to our log, never into the replies
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the launcher's to handle
    for name in modules:
        try:
            importlib.import_module(name)
        except Exception as exc:  # noqa: BLE001 - the child that needs it reports it itself
            print(f"fork server: could not import {name}: {exc!r}", file=sys.stderr, flush=True)
    _reply(replies, {"ready": os.getpid()})
    children: set[int] = set()
    pending = b""
    while True:
        ready, _, _ = select.select([requests], [], [], 0.05 if children else 1.0)
        for pid in list(children):
            try:
                done, status = os.waitpid(pid, os.WNOHANG)
            except ChildProcessError:  # reaped elsewhere: its status is lost, not a success
                done, status = pid, 1 << 8
            if done:
                children.discard(pid)
                _reply(replies, {"exit": pid, "code": os.waitstatus_to_exitcode(status)})
        if not ready:
            continue
        chunk = os.read(requests, 1 << 16)
        if not chunk:
            return 0  # the launcher closed us; children stop with us (parent-death signal)
        pending += chunk
        while b"\n" in pending:
            line, pending = pending.split(b"\n", 1)
            try:
                req = json.loads(line)
                if not isinstance(req["args"], list):
                    raise TypeError("args must be a list")
                module, args, log = str(req["module"]), [str(a) for a in req["args"]], \
                    str(req["log"])
                env = req.get("env", {})
                if not isinstance(env, dict) or not all(
                        isinstance(k, str) and isinstance(v, str) for k, v in env.items()):
                    raise TypeError("env must map names to strings")
            except (ValueError, KeyError, TypeError) as exc:
                _reply(replies, {"error": f"bad request: {exc}"})
                continue
            sys.stdout.flush()
            sys.stderr.flush()
            server_pid = os.getpid()  # before the fork: getppid() after it races our death
            pid = os.fork()
            if pid == 0:  # the child: nothing on the way out of this loop catches SystemExit
                raise SystemExit(_run_child(module, args, log, server_pid, [requests, replies],
                                            env))
            children.add(pid)
            _reply(replies, {"pid": pid})


# --- the launcher's side ------------------------------------------------------------------------

class ForkServer:
    """The launcher's handle on a fork server: `spawn` a child, follow its exit."""

    def __init__(self, modules: list[str], log_path: Path, *, label: str = "",
                 env: dict[str, str] | None = None) -> None:
        """`label` goes on the server's command line, which its children share (`ps`,
        `pgrep -f` find them by it): bher run passes its run directory."""
        env = {**(os.environ if env is None else env), PARENT_ENV: str(os.getpid())}
        with log_path.open("a") as log:
            self.proc = subprocess.Popen(
                [sys.executable, "-m", "bher.app.forkserver", "--label", label, *modules],
                stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=log,
                start_new_session=True, env=env)
        assert self.proc.stdin is not None and self.proc.stdout is not None
        self._in, self._out = self.proc.stdin, self.proc.stdout.fileno()
        os.set_blocking(self._out, False)
        self._buffer = b""
        self._ready = False
        self.dead = False
        self.codes: dict[int, int] = {}  # pid: exit code, once the server has reported it

    def _read(self, timeout: float) -> list[dict[str, Any]]:
        """The complete messages that arrive within `timeout` seconds (0: those waiting)."""
        if self.dead:
            return []
        ready, _, _ = select.select([self._out], [], [], max(0.0, timeout))
        if ready:
            try:
                chunk = os.read(self._out, 1 << 16)
            except BlockingIOError:
                chunk = None
            if chunk == b"":
                self.dead = True
            elif chunk:
                self._buffer += chunk
        messages = []
        while b"\n" in self._buffer:
            line, self._buffer = self._buffer.split(b"\n", 1)
            try:
                messages.append(json.loads(line))
            except ValueError:
                continue
        for m in messages:
            if "exit" in m:
                self.codes[int(m["exit"])] = int(m["code"])
            elif "pid" in m:  # a new child; an old one's code under a reused pid is not its
                self.codes.pop(int(m["pid"]), None)
        return messages

    def pump(self) -> None:
        """Take in the exits the server has reported so far."""
        while not self.dead and self._read(0.0):
            pass

    def _await(self, key: str, timeout: float) -> dict[str, Any]:
        deadline = time.monotonic() + timeout
        while True:
            for m in self._read(max(0.0, deadline - time.monotonic())):
                if key in m:
                    return m
                if "error" in m:
                    raise ForkServerError(m["error"])
            if self.dead:
                raise ForkServerError(f"the fork server exited (code {self.proc.poll()})")
            if time.monotonic() >= deadline:
                raise ForkServerError(f"no '{key}' from the fork server in {timeout:.0f} s")

    def spawn(self, module: str, args: list[str], log_path: Path,
              env: dict[str, str] | None = None) -> ServedProcess:
        """Fork `python -m module args`, its stdout and stderr appended to log_path, with
        `env` added to the server's environment."""
        if not self._ready:
            self._await("ready", READY_TIMEOUT_S)
            self._ready = True
        request = {"module": module, "args": list(args), "log": str(log_path),
                   "env": dict(env or {})}
        try:
            self._in.write((json.dumps(request) + "\n").encode())
            self._in.flush()
        except (BrokenPipeError, OSError) as exc:
            self.dead = True
            raise ForkServerError(f"the fork server is gone: {exc}") from exc
        return ServedProcess(self, int(self._await("pid", 30.0)["pid"]))

    @property
    def alive(self) -> bool:
        return not self.dead and self.proc.poll() is None

    def close(self, timeout: float = 5.0) -> None:
        """Stop the server (children still running get their parent-death signal)."""
        try:
            self._in.close()
        except OSError:
            pass
        try:
            self.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        self.pump()
        self.dead = True
        if self.proc.stdout is not None:
            self.proc.stdout.close()


class ServedProcess:
    """A child forked by the server, with the part of `subprocess.Popen` that the launcher
    uses. Its exit code is the server's report; if the server died first, the code is lost
    and reads as 1 once the child is gone."""

    def __init__(self, server: ForkServer, pid: int) -> None:
        self.server, self.pid = server, pid
        self.returncode: int | None = None
        # a handle on this very process: its exit shows (also as an unreaped zombie) and
        # signals reach it even after its pid is reused; Linux >= 5.3
        try:
            self._pidfd: int | None = os.pidfd_open(pid)
        except (AttributeError, OSError):
            self._pidfd = None

    def _gone(self) -> bool:
        if self._pidfd is not None:
            return bool(select.select([self._pidfd], [], [], 0.0)[0])
        return not _exists(self.pid)

    def poll(self) -> int | None:
        if self.returncode is None:
            self.server.pump()
            if self.pid in self.server.codes:
                self.returncode = self.server.codes[self.pid]
            elif self.server.dead and self._gone():
                self.returncode = 1
            if self.returncode is not None and self._pidfd is not None:
                os.close(self._pidfd)
                self._pidfd = None
        return self.returncode

    def wait(self, timeout: float | None = None) -> int:
        deadline = None if timeout is None else time.monotonic() + timeout
        while self.poll() is None:
            if deadline is not None and time.monotonic() >= deadline:
                raise subprocess.TimeoutExpired(f"pid {self.pid}", timeout or 0.0)
            if self.server.dead:
                time.sleep(0.05)
            else:
                self.server._read(0.05 if deadline is None
                                  else min(0.05, max(0.0, deadline - time.monotonic())))
        return self.returncode  # type: ignore[return-value]

    def send_signal(self, sig: int) -> None:
        if self.poll() is None:
            try:
                if self._pidfd is not None:
                    signal.pidfd_send_signal(self._pidfd, sig)
                else:
                    os.kill(self.pid, sig)
            except ProcessLookupError:
                pass

    def terminate(self) -> None:
        self.send_signal(signal.SIGTERM)

    def kill(self) -> None:
        self.send_signal(signal.SIGKILL)


def _exists(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


if __name__ == "__main__":
    sys.exit(serve(sys.argv[1:]))

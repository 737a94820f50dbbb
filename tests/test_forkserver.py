"""The fork server that starts bher run's children: exit codes, logs, sessions, signals, its
own death, bad requests; and a bher run whose children it forked."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from helpers import wait_for

from bher.app.forkserver import ForkServer, ForkServerError
from bher.common.bus.parent import PARENT_ENV

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="Linux fork server")

CHILD = '''
import os, sys, time
from bher.common.bus.parent import PARENT_ENV, watch_parent
mode = sys.argv[1]
print("argv", sys.argv[1:], "parent", os.environ.get(PARENT_ENV), "ppid", os.getppid(),
      "own session", os.getsid(0) == os.getpid(), "name", __name__, flush=True)
if mode == "code":
    sys.exit(int(sys.argv[2]))
if mode == "message":
    sys.exit("a message for the log")
if mode == "raise":
    raise RuntimeError("boom in the child")
if mode == "sleep":
    watch_parent()
    time.sleep(60)
if mode == "exit-hooks":  # ends as an interpreter does: atexit, then non-daemon threads
    import atexit, threading
    atexit.register(lambda: print("atexit ran", flush=True))
    threading.Thread(target=lambda: (time.sleep(0.3), print("thread finished"))).start()
'''


@pytest.fixture
def server(tmp_path):
    (tmp_path / "fs_child.py").write_text(CHILD)
    (tmp_path / "fspkg").mkdir()
    (tmp_path / "fspkg" / "__init__.py").write_text("")
    (tmp_path / "fspkg" / "once.py").write_text('print("body ran as", __name__, flush=True)\n')
    env = {**os.environ, "PYTHONPATH": f"{tmp_path}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"}
    fs = ForkServer(["json", "fspkg.once"], tmp_path / "server.log", label="test-label", env=env)
    yield fs
    fs.close()


def test_exit_codes_output_and_environment(server, tmp_path) -> None:
    log = tmp_path / "a.log"
    child = server.spawn("fs_child", ["code", "3"], log)
    assert child.wait(timeout=30) == 3 and child.poll() == 3
    out = log.read_text()
    assert "argv ['code', '3']" in out and f"parent {server.proc.pid}" in out
    assert f"ppid {server.proc.pid}" in out and "own session True" in out
    assert "name __main__" in out

    assert server.spawn("fs_child", ["code", "0"], tmp_path / "b.log").wait(timeout=30) == 0
    msg = server.spawn("fs_child", ["message"], tmp_path / "c.log")
    assert msg.wait(timeout=30) == 1
    assert "a message for the log" in (tmp_path / "c.log").read_text()
    boom = server.spawn("fs_child", ["raise"], tmp_path / "d.log")
    assert boom.wait(timeout=30) == 1
    text = (tmp_path / "d.log").read_text()
    assert "Traceback" in text and "RuntimeError: boom in the child" in text
    # a preloaded module runs once in the child, as __main__, as `python -m` runs it
    assert server.spawn("fspkg.once", [], tmp_path / "once.log").wait(timeout=30) == 0
    assert (tmp_path / "once.log").read_text() == "body ran as __main__\n"
    hooks = server.spawn("fs_child", ["exit-hooks"], tmp_path / "h.log")
    assert hooks.wait(timeout=30) == 0
    text = (tmp_path / "h.log").read_text()
    assert "thread finished" in text and "atexit ran" in text, text
    missing = server.spawn("no_such_module_here", [], tmp_path / "e.log")
    assert missing.wait(timeout=30) == 1
    assert "No module named no_such_module_here" in (tmp_path / "e.log").read_text()


def test_signals_and_timeouts_reach_the_child(server, tmp_path) -> None:
    child = server.spawn("fs_child", ["sleep"], tmp_path / "s.log")
    assert child.poll() is None
    with pytest.raises(subprocess.TimeoutExpired):
        child.wait(timeout=0.3)
    child.kill()
    assert child.wait(timeout=30) == -signal.SIGKILL
    other = server.spawn("fs_child", ["sleep"], tmp_path / "t.log")
    other.terminate()
    assert other.wait(timeout=30) == -signal.SIGTERM
    other.kill()  # already gone: no error


def test_children_share_the_server_s_label_and_get_their_own_name(server, tmp_path) -> None:
    child = server.spawn("fs_child", ["sleep"], tmp_path / "s.log")
    try:
        wait_for(lambda: (tmp_path / "s.log").exists() and (tmp_path / "s.log").read_text(),
                 30, "the child's first line")
        found = subprocess.run(["pgrep", "-f", "test-label"], capture_output=True,
                               text=True).stdout.split()
        assert {str(server.proc.pid), str(child.pid)} <= set(found)
        assert Path(f"/proc/{child.pid}/comm").read_text().strip() == "bher-fs_child"
    finally:
        child.kill()
        child.wait(timeout=30)


def test_a_dead_server_stops_its_children_and_refuses_new_ones(server, tmp_path) -> None:
    child = server.spawn("fs_child", ["sleep"], tmp_path / "s.log")
    wait_for(lambda: (tmp_path / "s.log").exists() and (tmp_path / "s.log").read_text(),
             30, "the child to run")
    os.kill(server.proc.pid, signal.SIGKILL)
    # the child's parent-death signal stops it; its exit code is lost with the server
    assert child.wait(timeout=30) == 1
    assert not server.alive
    with pytest.raises(ForkServerError):
        server.spawn("fs_child", ["code", "0"], tmp_path / "x.log")


def test_a_bad_request_is_answered_with_an_error_and_changes_nothing(tmp_path) -> None:
    proc = subprocess.Popen([sys.executable, "-m", "bher.app.forkserver", "json"],
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
                            env={**os.environ, PARENT_ENV: str(os.getpid())})
    try:
        assert "ready" in json.loads(proc.stdout.readline())
        for bad in ("not json", json.dumps({"module": "json"}), json.dumps([1, 2]),
                    json.dumps({"module": "json", "args": "--help", "log": "x"})):
            proc.stdin.write(bad + "\n")
            proc.stdin.flush()
            assert "bad request" in json.loads(proc.stdout.readline())["error"]
        proc.stdin.write(json.dumps({"module": "json.tool", "args": ["--help"],
                                     "log": str(tmp_path / "ok.log")}) + "\n")
        proc.stdin.flush()
        pid = json.loads(proc.stdout.readline())["pid"]
        assert json.loads(proc.stdout.readline()) == {"exit": pid, "code": 0}
        assert "usage" in (tmp_path / "ok.log").read_text()
    finally:
        proc.stdin.close()
        assert proc.wait(timeout=30) == 0  # stdin closed: the server stops


def test_the_launcher_dying_stops_the_server(tmp_path) -> None:
    """kill -9 of the process that made the server: the server stops (parent-death signal)."""
    code = ("import sys, time; from pathlib import Path\n"
            "from bher.app.forkserver import ForkServer\n"
            f"fs = ForkServer(['json'], Path({str(tmp_path / 'server.log')!r}))\n"
            "fs.spawn('json.tool', ['--help'], Path(sys.argv[1])).wait(30)\n"
            "print(fs.proc.pid, flush=True); time.sleep(60)\n")
    parent = subprocess.Popen([sys.executable, "-c", code, str(tmp_path / "c.log")],
                              stdout=subprocess.PIPE, text=True)
    server_pid = int(parent.stdout.readline())
    parent.kill()
    parent.wait()
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline and Path(f"/proc/{server_pid}").exists():
        time.sleep(0.05)
    assert not Path(f"/proc/{server_pid}").exists()


@pytest.mark.parametrize("name", ["FetchReach", "SawyerReach", "Point2DLargeEnv", "FetchPush-v4"])
def test_simulator_imports_are_modules_that_make_env_imports(name: str) -> None:
    """What the fork server imports ahead for an env is what building that env imports
    anyway (in a fresh interpreter): nothing extra, no misspelt module."""
    code = ("import sys\n"
            "from bher.common.envs.registry import make_env, simulator_imports\n"
            f"mods = simulator_imports({name!r})\n"
            "assert mods and not any(m in sys.modules for m in mods if 'bher' not in m), mods\n"
            f"make_env({name!r}).close()\n"
            "print([m for m in mods if m not in sys.modules])\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip().splitlines()[-1] == "[]"


def test_bher_run_starts_its_children_itself_when_the_fork_server_dies(tmp_path, monkeypatch,
                                                                        caplog) -> None:
    from bher.app.launch import Launcher
    from bher.common.config.settings import build_config

    (tmp_path / "mods").mkdir()
    (tmp_path / "mods" / "dies_on_import.py").write_text("import os\nos._exit(7)\n")
    monkeypatch.setenv("PYTHONPATH", f"{tmp_path / 'mods'}{os.pathsep}"
                       f"{os.environ.get('PYTHONPATH', '')}")
    cfg = build_config("Point2DLargeEnv", overrides={"out": str(tmp_path / "run"), "epochs": 2})
    launcher = Launcher(cfg, progress=False)
    monkeypatch.setattr(launcher, "_preload_modules", lambda: ["dies_on_import"])
    with caplog.at_level("WARNING", logger="bher.run"):
        out = launcher.run()
    assert "fork server" in caplog.text and "own interpreter" in caplog.text
    assert all(code == 0 for code in out.returncodes.values()), out.returncodes
    assert sorted(out.evals) == [1, 2] and "forkserver" not in out.cpu_s

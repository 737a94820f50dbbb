"""`bher run`: the embedded default. An in-process Zenoh router on a free loopback port, and the
replay, the learner, the actors and the evaluator as separate processes connected to it; shows
progress, writes the run directory, and stops every process at the end or on Ctrl-C.
"""

from __future__ import annotations

import logging
import os
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import psutil

from bher.app.forkserver import ForkServer, ForkServerError, ServedProcess
from bher.app.progress import EpochProgress
from bher.common.bus import session as bus
from bher.common.bus.keys import Keys
from bher.common.bus.messages import decode_metrics, encode_control
from bher.common.bus.parent import PARENT_ENV
from bher.common.bus.shm import prune_orphans
from bher.common.config.flags import DEFAULT_PREFETCH
from bher.common.config.record import prepare_run_dir
from bher.common.config.run import resolve_run
from bher.common.config.settings import TrainConfig
from bher.common.cores import pin_to_cpus, split_cpus
from bher.common.metrics import epoch_line

log = logging.getLogger("bher.run")


MAX_LOG_BYTES = 64 << 20
"""A child's log in the run directory is cut to `<name>.log.1` past this size (two at most)."""


def cap_log(path: Path, max_bytes: int) -> bool:
    """Bound a log that a child appends to: past max_bytes its content moves to `<path>.1`
    (replacing the older one) and the file starts again empty. The child opened it with
    O_APPEND, so its next write lands at the new end. Returns whether it was cut."""
    try:
        if path.stat().st_size <= max_bytes:
            return False
        shutil.copyfile(path, path.with_name(path.name + ".1"))
        with path.open("r+b") as fh:
            fh.truncate(0)
    except OSError as exc:
        log.warning("could not cap %s: %s", path, exc)
        return False
    return True


@dataclass
class Child:
    name: str
    cmd: list[str]
    proc: subprocess.Popen | ServedProcess | None = None
    log_path: Path | None = None
    restarts: int = 0


@dataclass
class RunOutcome:
    run_dir: Path
    success_rates: list[float]
    returncodes: dict[str, int | None] = field(default_factory=dict)
    interrupted: bool = False
    evals: dict[int, float] = field(default_factory=dict)  # epoch (1-based) -> success, live
    actor_steps_per_s: dict[str, list[float]] = field(default_factory=dict)  # per episode batch
    cpu_s: dict[str, float] = field(default_factory=dict)  # CPU seconds of each child process
    learner_epoch_at_eval: dict[int, int] = field(default_factory=dict)  # the lag, per eval


def _times(proc: psutil.Process, own: bool = False) -> float:
    t = proc.cpu_times()
    # with its reaped children's unless `own`: an exited env worker's seconds still count
    return t.user + t.system + (0.0 if own else t.children_user + t.children_system)


def own_cpu_seconds(pid: int) -> float | None:
    """User + system CPU seconds of one process alone (not of its children); None if gone."""
    try:
        return _times(psutil.Process(pid), own=True)
    except psutil.Error:
        return None


def cpu_seconds(pid: int) -> float | None:
    """User + system CPU seconds of a running process and of its descendants, live (an
    evaluator's env workers, say) or reaped; None where unknown."""
    try:
        proc = psutil.Process(pid)
        total = _times(proc)
        family = proc.children(recursive=True)
    except psutil.Error:
        return None
    for child in family:
        try:
            total += _times(child)
        except psutil.Error:
            continue  # gone meanwhile: its parent has its seconds once it reaps it
    return total


class CpuShare:
    """Each child's share of one core since the last sample, from its CPU seconds."""

    def __init__(self) -> None:
        self.total: dict[str, float] = {}  # every process a name has had, restarts included
        self.share: dict[str, float] = {}
        self._seen: dict[str, tuple[int, float, float]] = {}  # name: (pid, CPU s, when)

    def sample(self, children: list[Child]) -> None:
        now = time.monotonic()
        share: dict[str, float] = {}
        for c in children:
            if c.proc is None or c.proc.poll() is not None:
                continue
            cpu = cpu_seconds(c.proc.pid)
            if cpu is None:
                continue
            pid, before, when = self._seen.get(c.name, (c.proc.pid, 0.0, now))
            used = cpu - before if pid == c.proc.pid else cpu  # a restart begins at 0
            used = max(0.0, used)  # a descendant ended and was never waited for
            self.total[c.name] = self.total.get(c.name, 0.0) + used
            if now > when:
                share[c.name] = max(0.0, used / (now - when))
            self._seen[c.name] = (c.proc.pid, cpu, now)
        if share:
            self.share = share

    def line(self) -> str:
        """e.g. 'replay 35% learner 92% actors 61% evaluator 40%' (of one core each)."""
        groups: dict[str, float] = {}
        for name, share in self.share.items():
            key = "actors" if name.startswith("actor-") else name
            groups[key] = groups.get(key, 0.0) + share
        return " ".join(f"{k} {100 * v:.0f}%" for k, v in groups.items())


def split_heads(k: int, actors: int) -> list[list[int]]:
    """K heads over `actors` processes, as evenly as possible, contiguous."""
    actors = max(1, min(actors, k))
    bounds = [round(i * k / actors) for i in range(actors + 1)]
    return [list(range(bounds[i], bounds[i + 1])) for i in range(actors)]


def run_name(run_dir: Path) -> str:
    name = re.sub(r"[^A-Za-z0-9_.-]", "-", run_dir.resolve().name)[:60].lstrip("-._")
    return name or "run"


class Launcher:
    def __init__(self, cfg: TrainConfig, *, actors: int = 2, sync: bool = False,
                 tolerance: float = 1.0, publish_every: float = 0.0, shm: bool = True,
                 progress: bool = True, prefetch: int = DEFAULT_PREFETCH,
                 child_args: list[str] | None = None,
                 until_success: float | None = None, preload: bool = True,
                 training_nice: int = 10, publish_process: bool = False,
                 learner_cpus: tuple[int, ...] = ()) -> None:
        if not 0 <= training_nice <= 19:  # before the run directory is made
            raise ValueError(f"training_nice must be in [0, 19], got {training_nice}")
        # the learner on cores of its own, everything else (this launcher and its router
        # too) on the others: its update loop then shares its cores with nothing
        self.learner_cpus, self.other_cpus = (split_cpus(learner_cpus) if learner_cpus
                                              else (set(), set()))
        # an unknown name fails here, before any process starts
        run = resolve_run(cfg)  # a copy: `cfg` stays the caller's as it was
        self.cfg, self.run_dir = run.cfg, run.run_dir
        # recorded: every child reads the run directory from the config.toml it is given
        self.cfg.out = str(self.run_dir)
        self.config_path = prepare_run_dir(self.cfg, self.run_dir)
        (self.run_dir / "logs").mkdir(exist_ok=True)
        self.keys = Keys(run_name(self.run_dir))
        self.actors, self.sync, self.tolerance = actors, sync, tolerance
        self.publish_every = publish_every
        self.publish_process = publish_process  # the learner's weights from a child of its own
        self.prefetch = prefetch  # the learner's minibatch requests in flight
        self.shm, self.progress = shm, progress
        self.child_args = child_args or []
        self.max_restarts = 3
        self.max_log_bytes = MAX_LOG_BYTES
        self.until_success = until_success  # tests: stop once an evaluation reaches it
        # the replay, the learner and the actors run below the evaluator's CPU priority: the
        # learner does not wait for the evaluation, and on shared cores training would starve
        # it (the success rates, and with until_success the run's end, trailing by epochs)
        self.training_nice = training_nice
        # once training is over, how long the evaluator may go without a result before it is
        # stopped (it plays the epochs it holds, at most 64, one evaluation each)
        self.eval_wait_s = 300.0
        # children forked from one process that imported their libraries once (Linux only:
        # elsewhere fork after those imports is not safe); else each its own interpreter
        self.preload = preload and sys.platform.startswith("linux")
        self.forks: ForkServer | None = None
        self._forks_failed = False
        self.stop = threading.Event()
        self.evals: dict[int, float] = {}
        self.actor_rates: dict[str, list[float]] = {}
        self.cpu = CpuShare()
        self.learner_epoch_at_eval: dict[int, int] = {}

    def _children(self, endpoint: str) -> list[Child]:
        common = ["--connect", endpoint, "--no-multicast", "--run", self.keys.run,
                  "--config", str(self.config_path), *self.child_args]
        if not self.shm:
            common.append("--no-shm")
        sync = ["--sync"] if self.sync else []
        py = [sys.executable, "-m"]
        mine: list[str] = []  # the learner's cores, and everyone else's
        theirs: list[str] = []
        if self.learner_cpus:
            others = [str(c) for c in sorted(self.other_cpus)]
            theirs = ["--cpus", *others]
            mine = ["--cpus", *(str(c) for c in sorted(self.learner_cpus))]
            if self.publish_process:  # its encoding off the update loop's cores too
                mine += ["--publish-cpus", *others]
        evaluator = [*common, *theirs]  # at the launcher's own priority, the others below
        if self.training_nice:
            common = [*common, "--nice", str(self.training_nice)]
        children = [
            Child("replay", [*py, "bher.replay.main", *common, *theirs, *sync,
                             "--tolerance", str(self.tolerance),
                             "--data-dir", str(self.run_dir / "replay")]),
            Child("learner", [*py, "bher.learner.main", *common, *mine,
                              "--prefetch", str(self.prefetch),
                              *(["--publish-every", str(self.publish_every)]
                                if self.publish_every > 0 else []),
                              *(["--publish-process"] if self.publish_process else [])]),
            Child("evaluator", [*py, "bher.actor.main", *evaluator, "--eval"]),
        ]
        for heads in split_heads(self.cfg.agent.heads, self.actors):
            spec = f"{heads[0]}-{heads[-1]}"
            children.append(Child(f"actor-{spec}", [*py, "bher.actor.main", *common, *theirs,
                                                     *sync, "--head", spec]))
        return children

    def _start(self, child: Child, extra: tuple[str, ...] = ()) -> None:
        child.log_path = self.run_dir / "logs" / f"{child.name}.log"
        # own session: Ctrl-C reaches us only, and we stop the children in order
        # the child stops itself (and checkpoints) if this launcher dies, even by kill -9
        forks = None if self._forks_failed else self.forks
        if forks is not None and child.cmd[:2] == [sys.executable, "-m"]:
            try:
                if not forks.alive:
                    raise ForkServerError(f"it exited with code {forks.proc.poll()}")
                child.proc = forks.spawn(child.cmd[2], [*child.cmd[3:], *extra], child.log_path)
                return
            except ForkServerError as exc:  # from now on every child gets its own interpreter
                log.warning("fork server: %s (see %s); starting %s and the processes after it "
                            "in their own interpreters", exc,
                            self.run_dir / "logs" / "forkserver.log", child.name)
                self._forks_failed = True
                if forks.alive:  # hung: it might still fork this request late, a second copy
                    forks.proc.kill()  # its children stop with it and are started again
        env = {**os.environ, PARENT_ENV: str(os.getpid())}
        with child.log_path.open("a") as fh:
            child.proc = subprocess.Popen([*child.cmd, *extra], stdout=fh,
                                          stderr=subprocess.STDOUT, start_new_session=True,
                                          env=env)

    def _preload_modules(self) -> list[str]:
        from bher.common.envs.registry import simulator_imports

        return ["bher.replay.main", "bher.learner.main", "bher.actor.main",
                "torch.utils.tensorboard",  # the learner's metrics writer
                *simulator_imports(self.cfg.env, self.cfg.env_packages)]

    def _supervise(self, child: Child) -> None:
        """A child that died is started again (the learner resumes from its checkpoint, the
        replay restores from its log); the others wait for it meanwhile."""
        code = child.proc.returncode if child.proc else None
        if child.restarts >= self.max_restarts:
            raise RuntimeError(f"{child.name} exited with code {code} "
                               f"{child.restarts + 1} times; see {child.log_path}")
        child.restarts += 1
        EpochProgress.write(f"bher run: {child.name} exited with code {code}; starting it "
                            f"again ({child.restarts}/{self.max_restarts})")
        self._start(child, ("--resume",) if child.name == "learner" else ())

    def run(self) -> RunOutcome:
        if not self.learner_cpus:
            return self._run()
        saved = os.sched_getaffinity(0)
        pin_to_cpus(self.other_cpus)  # the router's threads and the fork server inherit it
        try:
            return self._run()
        finally:
            pin_to_cpus(saved)  # a caller in this process (a test) gets its cores back

    def _run(self) -> RunOutcome:
        prune_orphans()  # segments left by crashed runs
        if self.preload:  # first, so that its imports overlap the router's start (~0.5 s)
            self.forks = ForkServer(self._preload_modules(),
                                    self.run_dir / "logs" / "forkserver.log",
                                    label=str(self.run_dir))
        try:
            router, endpoint = bus.open_router(shm=None if self.shm else False)
            monitor = bus.open_session(bus.BusOptions(mode="client", connect=[endpoint],
                                                      multicast=False))
        except BaseException:
            if self.forks is not None:
                self.forks.close()
            raise
        inbox = bus.Inbox(monitor)
        inbox.subscriber("metrics", self.keys.all_metrics, with_key=True,
                         max_item_bytes=bus.SMALL_MESSAGE_BYTES)
        control = bus.publisher(monitor, self.keys.control)
        children = self._children(endpoint)
        previous = signal.signal(signal.SIGINT, lambda *_: self.stop.set())
        outcome = RunOutcome(self.run_dir, [])
        try:
            for child in children:
                self._start(child)
            print(f"bher run: router {endpoint}, run {self.keys.run}, "
                  f"{len(children) - 3} actor processes, logs in {self.run_dir / 'logs'}",
                  flush=True)
            self._watch(children, inbox)
            outcome.interrupted = self.stop.is_set()
            outcome.evals = dict(self.evals)
            outcome.actor_steps_per_s = {k: list(v) for k, v in self.actor_rates.items()}
            self.cpu.sample(children)
            outcome.cpu_s = dict(self.cpu.total)
            if self.forks is not None and (own := own_cpu_seconds(self.forks.proc.pid)):
                outcome.cpu_s["forkserver"] = own  # the imports the children did not repeat
            outcome.learner_epoch_at_eval = dict(self.learner_epoch_at_eval)
        finally:
            control.put(encode_control("stop"))
            self._shutdown(children)
            signal.signal(signal.SIGINT, previous)
            inbox.close()
            bus.undeclare_all([control])
            monitor.close()
            router.close()
            if self.forks is not None:
                self.forks.close()
            prune_orphans()
        outcome.returncodes = {c.name: c.proc.returncode if c.proc else None for c in children}
        metrics = self.run_dir / "metrics.csv"
        if metrics.exists():
            from bher.app.plotting import plot_success
            from bher.common.metrics import read_metrics

            outcome.success_rates = [r["success_rate"] for r in read_metrics(metrics)]
            if outcome.success_rates:
                plot_success(metrics, self.run_dir / "success_rate.png",
                             f"{self.cfg.env} ({self.cfg.replay.priority})")
        return outcome

    def _watch(self, children: list[Child], inbox: bus.Inbox) -> None:
        learner = next(c for c in children if c.name == "learner")
        evaluator = next((c for c in children if c.name == "evaluator"), None)
        trained = False  # the learner finished its epochs; the evaluator may still be playing
        self._last_eval = time.monotonic()
        self._bar = EpochProgress(self.cfg.epochs, self.cfg.n_cycles, enabled=self.progress)
        self._epoch_shown = 0
        self._rows: dict[int, dict[str, Any]] = {}  # epoch: the learner's row, until evaluated
        self._steps: dict[str, tuple[float, float]] = {}  # actor: (steps/s, when received)
        next_log_check = time.monotonic() + 10.0
        next_cpu = time.monotonic()
        try:
            while not self.stop.is_set():
                for child in children:
                    code = child.proc.poll() if child.proc else 0
                    if code is not None and code != 0 and code != 2:
                        if trained:  # a child started now would wait for a stop already said
                            continue
                        self._supervise(child)  # crashed or killed: start it again
                    elif code == 2:  # a usage or configuration error: restarting cannot help
                        raise RuntimeError(f"{child.name} refused to start; see "
                                           f"{child.log_path}")
                if learner.proc is not None and learner.proc.poll() == 0:
                    # training is over: the evaluator plays the epochs it still holds (the
                    # learner did not wait for them) and exits
                    if not trained:
                        trained, self._last_eval = True, time.monotonic()
                    if evaluator is None or evaluator.proc is None or \
                            evaluator.proc.poll() is not None:
                        break
                    if time.monotonic() - self._last_eval > self.eval_wait_s:
                        EpochProgress.write(f"bher run: no evaluation in {self.eval_wait_s:.0f} "
                                            "s since training ended; stopping the evaluator")
                        break
                if time.monotonic() >= next_cpu:
                    self.cpu.sample(children)
                    next_cpu = time.monotonic() + 2.0
                if time.monotonic() >= next_log_check:
                    for child in children:
                        if child.log_path is not None:
                            cap_log(child.log_path, self.max_log_bytes)
                    next_log_check = time.monotonic() + 10.0
                item = inbox.get(timeout=0.2)
                while item is not None:
                    key, payload = item[1]
                    try:  # the sender is the key's last segment, never a payload field
                        self._on_metrics(*decode_metrics(payload, key.rsplit("/", 1)[-1]))
                    except Exception as exc:  # no message may stop the monitor
                        log.warning("ignored a metrics message on %s: %s", key, exc)
                    item = inbox.get(0.0)
        finally:
            self._bar.close()

    def _actor_steps_s(self, fresh_s: float = 10.0) -> float:
        """The actors' summed steps/s, counting only those heard from in the last fresh_s
        seconds: an actor that stopped (training over) no longer adds its last rate."""
        now = time.monotonic()
        return sum(rate for rate, when in self._steps.values() if now - when <= fresh_s)

    def _on_metrics(self, who: str, event: str, values: dict[str, Any]) -> None:
        if who.startswith("actor-"):
            rate = float(values.get("steps_per_s", 0.0))
            self._steps[who] = (rate, time.monotonic())
            self.actor_rates.setdefault(who, []).append(rate)
        elif who == "learner" and event == "cycle":
            self._epoch_shown = int(values["epoch"])
            self._bar.cycle(self._epoch_shown, f"actor steps/s {self._actor_steps_s():.0f}, "
                            f"updates {int(values['updates'])}, cpu {self.cpu.line()}")
        elif who == "learner" and event == "epoch":  # its row, all but the evaluation's
            self._rows[int(values["epoch"])] = values
        elif who == "evaluator" and event == "eval":
            epoch, rate = int(values["epoch"]), float(values["success_rate"])
            self.evals[epoch] = rate
            self._last_eval = time.monotonic()
            self.learner_epoch_at_eval[epoch] = self._epoch_shown
            if self.until_success is not None and rate >= self.until_success:
                self.stop.set()
            behind = self._epoch_shown > epoch + 1  # the evaluator lags more than one epoch
            lag = f", learner at epoch {self._epoch_shown}" if behind else ""
            # the epoch line of metrics.csv's row (bher train's), with the live figures after
            row = {**self._rows.pop(epoch, {}), "epoch": epoch, "success_rate": rate}
            self._bar.write(epoch_line(
                row, f"(evaluated in {float(values.get('eval_s', 0.0)):.1f} s{lag})",
                f"actor steps/s {self._actor_steps_s():.0f}", f"cpu {self.cpu.line()}"))

    def _shutdown(self, children: list[Child], grace_s: float = 10.0) -> None:
        """SIGTERM every child still running (they checkpoint and close), then SIGKILL."""
        for child in reversed(children):
            if child.proc is not None and child.proc.poll() is None:
                child.proc.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + grace_s
        for child in children:
            if child.proc is None:
                continue
            try:
                child.proc.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                log.warning("%s did not stop in %.0f s: killed", child.name, grace_s)
                child.proc.kill()
                child.proc.wait()

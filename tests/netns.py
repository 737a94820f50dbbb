"""Hosts on one machine: a network namespace per host, each linked by a veth pair to a switch
(a namespace holding a bridge). Used by the multi-host tests and bench/bench_hosts.py; it needs
root and iproute2 (`why_no_namespaces` says what is missing)."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest
from helpers import LoggedProcs, stop_processes

NETNS_ETC = Path("/etc/netns")


def ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *args], capture_output=True, text=True, check=check, timeout=30)


def why_no_namespaces(prefix: str) -> str | None:
    if sys.platform != "linux":
        return "network namespaces are Linux only"
    if os.geteuid() != 0:
        return "making network namespaces needs root (ip netns add)"
    if shutil.which("ip") is None:
        return "iproute2's `ip` is not installed"
    probe = f"{prefix}-probe"
    r = ip("netns", "add", probe, check=False)
    if r.returncode != 0:
        return f"`ip netns add` failed here: {r.stderr.strip()}"
    try:
        for args in (("link", "add", "pa", "type", "veth", "peer", "name", "pb"),
                     ("link", "add", "pbr", "type", "bridge")):
            r = ip("-n", probe, *args, check=False)
            if r.returncode != 0:
                return f"`ip {' '.join(args)}` failed in a namespace: {r.stderr.strip()}"
    finally:
        ip("netns", "del", probe, check=False)
    return None


class Network:
    """A switch namespace with a bridge, and hosts linked to it by veth pairs."""

    def __init__(self, prefix: str) -> None:
        self.prefix = prefix
        self.namespaces: list[str] = []
        self.etc_made = not NETNS_ETC.exists()
        self.links: dict[str, tuple[str, str]] = {}  # host -> (namespace, interface)
        self.switch = self._add(f"{self.prefix}-sw")
        self.ns_exec(self.switch, "ip", "link", "add", "br0", "type", "bridge")
        self.ns_exec(self.switch, "ip", "link", "set", "br0", "up")

    def _add(self, name: str) -> str:
        ip("netns", "del", name, check=False)  # a leftover of a killed run with our pid
        ip("netns", "add", name)
        self.namespaces.append(name)
        ip("-n", name, "link", "set", "lo", "up")
        return name

    def ns_exec(self, ns: str, *cmd: str) -> str:
        return ip("netns", "exec", ns, *cmd).stdout

    def host(self, name: str, address: str) -> str:
        ns = self._add(f"{self.prefix}-{name}")
        i = len(self.namespaces)
        inside, outside = f"{self.prefix[-6:]}h{i}", f"{self.prefix[-6:]}s{i}"
        ip("link", "add", inside, "netns", ns, "type", "veth", "peer", "name", outside,
            "netns", self.switch)
        ip("-n", self.switch, "link", "set", outside, "master", "br0", "up")
        ip("-n", ns, "addr", "add", f"{address}/24", "dev", inside)
        ip("-n", ns, "link", "set", inside, "up")
        self.links[name] = (ns, inside)
        return ns

    def etc(self, host: str, **files: str) -> None:
        """Files that replace /etc/NAME for the processes of this host (hosts, resolv.conf)."""
        d = NETNS_ETC / self.links[host][0]
        d.mkdir(parents=True, exist_ok=True)
        for name, text in files.items():
            (d / name.replace("_", ".")).write_text(text)

    def bytes(self, host: str, direction: str) -> int:
        ns, dev = self.links[host]
        return int(self.ns_exec(ns, "cat", f"/sys/class/net/{dev}/statistics/{direction}_bytes"))

    def close(self) -> None:
        for ns in reversed(self.namespaces):  # deleting a namespace deletes its veth ends
            ip("netns", "del", ns, check=False)
            shutil.rmtree(NETNS_ETC / ns, ignore_errors=True)
        self.namespaces.clear()
        if self.etc_made:
            try:
                NETNS_ETC.rmdir()
            except OSError:
                pass


@contextmanager
def made_network(prefix: str) -> Iterator[Network]:
    """A Network, skipping the test where namespaces cannot be made; every namespace removed
    after it, pass or fail."""
    why = why_no_namespaces(prefix)
    if why:
        pytest.skip(why)
    net = Network(prefix)
    try:
        yield net
    finally:
        net.close()
        left = ip("netns", "list", check=False).stdout
        assert prefix + "-" not in left, f"namespaces left behind: {left}"


class Hosts(LoggedProcs):
    """Processes started in namespaces, with logs; all stopped in the end, pass or fail."""

    def start(self, name: str, ns: str, args: list[str], **env: str) -> None:
        environ = {k: v for k, v in os.environ.items() if not k.startswith("BHER_")}
        environ.update(env)
        with (self.log_dir / f"{name}.log").open("w") as fh:
            self.procs[name] = subprocess.Popen(
                ["ip", "netns", "exec", ns, sys.executable, *args], stdout=fh,
                stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, env=environ,
                cwd=self.log_dir)

    def wait(self, name: str, timeout: float) -> int:
        try:
            return self.procs[name].wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            raise AssertionError(f"{name} runs after {timeout:.0f} s\n{self.logs()}") from None

    def stop(self, grace: float = 15.0) -> None:
        # `ip netns exec` execs the command: SIGTERM reaches the process itself
        stop_processes(self.procs.values(), grace)

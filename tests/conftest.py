"""Shared fixtures: an in-process Zenoh router on loopback and client sessions to it."""

from __future__ import annotations

from collections.abc import Callable, Iterator

import pytest
import zenoh

from bher.common.bus import session as bus


@pytest.fixture
def router() -> Iterator[str]:
    session, endpoint = bus.open_router()
    try:
        yield endpoint
    finally:
        session.close()


@pytest.fixture
def client(router: str) -> Iterator[Callable[[], zenoh.Session]]:
    opened: list[zenoh.Session] = []

    def make() -> zenoh.Session:
        s = bus.open_session(bus.BusOptions(mode="client", connect=[router], multicast=False))
        opened.append(s)
        return s

    try:
        yield make
    finally:
        for s in opened:
            s.close()


@pytest.fixture
def processes(tmp_path):
    """The compose services' commands as local processes (test_deploy's `Processes`), all
    stopped after the test, pass or fail."""
    from test_deploy import Processes

    procs = Processes(tmp_path / "logs")
    try:
        yield procs
    finally:
        procs.stop()


@pytest.fixture
def network(request):
    """Hosts as network namespaces (tests/netns.py), named after the test module's PREFIX;
    the test is skipped where they cannot be made."""
    from netns import made_network

    with made_network(request.module.PREFIX) as net:
        yield net


@pytest.fixture
def hosts(tmp_path):
    """Processes started in those namespaces, all stopped after the test, pass or fail."""
    from netns import Hosts

    h = Hosts(tmp_path)
    try:
        yield h
    finally:
        h.stop()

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

"""The head of a `docker compose up --scale actor=N` replica, from its DNS name.

Compose names a scaled service's containers <project>-<service>-<index> (v1: with '_') but
gives them no variable with the index, and their host name is the container id. Docker's
embedded DNS answers a reverse (PTR) query for a container's address with that name,
'<project>-actor-3.<network>'. /etc/hosts (which the C resolver reads first) maps the address
to the container id only, so the query goes to the DNS server itself.
"""

from __future__ import annotations

import logging
import re
import socket

HEAD_ENV = "BHER_HEAD"

_REPLICA = re.compile(r"[-_](\d+)$")
_REPLICA_HEAD = re.compile(r"^replica(?:\+(\d+))?$")


def reverse_dns(ip: str, server: str | None = None, port: int = 53,
                timeout: float = 2.0) -> str:
    """The name a DNS server gives to an address (one PTR query; dnspython). `server` defaults
    to the first nameserver of /etc/resolv.conf (in a container: Docker's embedded DNS)."""
    import dns.exception
    import dns.resolver
    import dns.reversename

    resolver = dns.resolver.Resolver(configure=server is None)
    if server is not None:
        resolver.nameservers = [server]
    resolver.port = port
    try:
        answer = resolver.resolve(dns.reversename.from_address(ip), "PTR", lifetime=timeout)
    except dns.exception.DNSException as exc:
        raise OSError(f"no PTR record for {ip}: {exc}") from None
    return str(answer[0].target).rstrip(".")


def replica_index(ip: str | None = None, server: str | None = None, port: int = 53) -> int:
    """This container's compose replica index (1-based), from its DNS name."""
    ip = ip or socket.gethostbyname(socket.gethostname())
    name = reverse_dns(ip, server, port)
    m = _REPLICA.search(name.split(".", 1)[0])
    if not m:
        raise ValueError(f"the DNS name {name!r} of {ip} ends in no replica index")
    return int(m.group(1))


def head_of(value: str, n_heads: int, index: int | None = None) -> str:
    """--head N; --head replica[+M]: (the compose replica index - 1 + M) mod K."""
    m = _REPLICA_HEAD.match(value.strip().lower())
    if not m:
        return value
    offset = int(m.group(1) or 0)
    if index is not None:
        return str((index - 1 + offset) % n_heads)
    try:
        index = replica_index()
    except (OSError, ValueError) as exc:
        raise ValueError(f"--head {value}: cannot find this container's replica index ({exc}); "
                         f"set {HEAD_ENV}=N or pass --head N") from None
    head = (index - 1 + offset) % n_heads
    logging.getLogger("bher.actor").info("compose replica %d of %d heads: head %d", index,
                                         n_heads, head)
    return str(head)


def actor_id(heads: list[int], host: str | None = None) -> str:
    """An actor's default id: its heads and its host (`h0-3.gpu-node-2`), so that two hosts'
    actors of the same heads are two actors to the replay's per-actor tables, not one. The
    host name is cut to what a key chunk may hold (letters, digits, _ . -; 64 in all)."""
    h = f"h{heads[0]}" if len(heads) == 1 else f"h{heads[0]}-{heads[-1]}"
    name = re.sub(r"[^A-Za-z0-9_.-]", "-", host if host is not None else socket.gethostname())
    name = name.strip("-.")[: 63 - len(h)]
    return f"{h}.{name}" if name else h

"""The head of a `docker compose up --scale actor=N` replica, from its DNS name.

Compose names a scaled service's containers <project>-<service>-<index> (v1: with '_') but
gives them no variable with the index, and their host name is the container id. Docker's
embedded DNS answers a reverse (PTR) query for a container's address with that name,
'<project>-actor-3.<network>'. /etc/hosts (which the C resolver reads first) maps the address
to the container id only, so the query goes to the DNS server itself.
"""

from __future__ import annotations

import logging
import random
import re
import socket
import struct

HEAD_ENV = "BHER_HEAD"

_REPLICA = re.compile(r"[-_](\d+)$")
_REPLICA_HEAD = re.compile(r"^replica(?:\+(\d+))?$")


def nameserver(resolv_conf: str = "/etc/resolv.conf") -> str:
    try:
        with open(resolv_conf) as fh:
            for line in fh:
                parts = line.split()
                if len(parts) >= 2 and parts[0] == "nameserver":
                    return parts[1]
    except OSError:
        pass
    return "127.0.0.11"  # Docker's embedded DNS


def _read_name(msg: bytes, pos: int) -> tuple[str, int]:
    """A (possibly compressed) domain name at `pos`; returns it and the position after it."""
    labels, end, jumps = [], None, 0
    while True:
        n = msg[pos]
        if n & 0xC0 == 0xC0:  # pointer
            if end is None:
                end = pos + 2
            pos = ((n & 0x3F) << 8) | msg[pos + 1]
            jumps += 1
            if jumps > 32:
                raise ValueError("DNS name compression loop")
        elif n == 0:
            return ".".join(labels), end if end is not None else pos + 1
        else:
            labels.append(msg[pos + 1:pos + 1 + n].decode("ascii", "replace"))
            pos += 1 + n


def reverse_dns(ip: str, server: str, port: int = 53, timeout: float = 2.0) -> str:
    """The name a DNS server gives to an IPv4 address (one PTR query over UDP)."""
    qid = random.randrange(1 << 16)
    qname = b"".join(bytes([len(p)]) + p.encode() for p in
                     [*reversed(ip.split(".")), "in-addr", "arpa"]) + b"\0"
    query = struct.pack(">HHHHHH", qid, 0x0100, 1, 0, 0, 0) + qname + struct.pack(">HH", 12, 1)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.settimeout(timeout)
        s.sendto(query, (server, port))
        msg = s.recv(4096)
    rid, flags, qd, an = struct.unpack(">HHHH", msg[:8])
    if rid != qid or flags & 0x000F:
        raise OSError(f"no PTR record for {ip} (DNS rcode {flags & 0x000F})")
    pos = 12
    for _ in range(qd):
        pos = _read_name(msg, pos)[1] + 4
    for _ in range(an):
        pos = _read_name(msg, pos)[1]
        rtype, _cls, _ttl, rdlen = struct.unpack(">HHIH", msg[pos:pos + 10])
        pos += 10
        if rtype == 12:
            return _read_name(msg, pos)[0]
        pos += rdlen
    raise OSError(f"no PTR record for {ip}")


def replica_index(ip: str | None = None, server: str | None = None, port: int = 53) -> int:
    """This container's compose replica index (1-based), from its DNS name."""
    ip = ip or socket.gethostbyname(socket.gethostname())
    name = reverse_dns(ip, server or nameserver(), port)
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
    except (OSError, ValueError, IndexError, struct.error) as exc:
        raise ValueError(f"--head {value}: cannot find this container's replica index ({exc}); "
                         f"set {HEAD_ENV}=N or pass --head N") from None
    head = (index - 1 + offset) % n_heads
    logging.getLogger("bher.actor").info("compose replica %d of %d heads: head %d", index,
                                         n_heads, head)
    return str(head)

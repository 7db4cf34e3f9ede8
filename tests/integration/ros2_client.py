"""A ROS 2 service client that behaves on the wire as rmw_zenoh_cpp's does, for tests.

Independent of ``ik_service.ros2.rmw`` on purpose (its own token parser, its own attachment
packing), so the adapter is checked against a second reading of rmw_zenoh's source:

- ``ClientData::send_request``: target ALL_COMPLETE, consolidation NONE, the 33-byte attachment
  (``int64 seq``, ``int64 timestamp``, LEB128 16, 16-byte GID), sequence numbers from 1;
- ``Entity::make``: at least the node-name component, every component non-empty, 13 for entities,
  a QoS chunk of 6 ``:`` groups whose history, deadline, lifespan and liveliness groups have 2, 2,
  2 and 3 ``,`` fields (numbers or empty);
- ``GraphCache::service_server_is_available``: an SS token with the name and type, no hash check.
"""

from __future__ import annotations

import itertools
import os
import struct
import threading
import time
from typing import Any, NamedTuple

import zenoh

ROOT = "@ros2_lv"


class Token(NamedTuple):
    domain: int
    zid: str
    nid: str
    eid: str
    kind: str
    enclave: str
    namespace: str
    node: str
    name: str = ""
    type_name: str = ""
    type_hash: str = ""
    qos: tuple[tuple[str, ...], ...] = ()


def parse(key: str) -> Token:
    parts = key.split("/")
    if parts[0] != ROOT or len(parts) < 9 or not all(parts):
        raise ValueError(f"bad token {key!r}")
    d, zid, nid, eid, kind, enclave, ns, node = parts[1:9]
    head = (int(d), zid, nid, eid, kind, enclave.replace("%", "/"), ns.replace("%", "/"), node)
    if kind == "NN":
        if len(parts) != 9:
            raise ValueError(f"node token with {len(parts)} components")
        return Token(*head)
    if kind not in ("MP", "MS", "SS", "SC") or len(parts) != 13:
        raise ValueError(f"entity token {key!r}: kind {kind}, {len(parts)} components")
    name, type_name, type_hash, qos = parts[9:]
    groups = qos.split(":")
    shape = [1, 1, 2, 2, 2, 3]
    if len(groups) != 6:
        raise ValueError(f"QoS {qos!r}")
    fields = tuple(tuple(g.split(",")) for g in groups)
    if [len(f) for f in fields] != shape or not all(
        x == "" or x.isdigit() for f in fields for x in f
    ):
        raise ValueError(f"QoS {qos!r}")
    return Token(*head, name.replace("%", "/"), type_name, type_hash, fields)


def attachment(seq: int, gid: bytes) -> bytes:
    return struct.pack("<qq", seq, time.time_ns()) + bytes([16]) + gid


class RmwClient:
    """One ROS "node" with service clients on a zenoh session."""

    def __init__(self, session: zenoh.Session, domain: int = 0) -> None:
        self.z, self.domain = session, domain
        self.gid = os.urandom(16)
        self._seq = itertools.count(1)

    def tokens(self, timeout: float = 10.0) -> list[str]:
        replies = self.z.liveliness().get(f"{ROOT}/{self.domain}/**", timeout=timeout)
        return [str(r.ok.key_expr) for r in replies if r.ok is not None]

    def graph(self) -> list[Token]:
        return [parse(t) for t in self.tokens()]

    def service_list(self) -> list[tuple[str, str]]:
        """``ros2 service list -t``: (name, pkg/srv/Type) of every SS token."""
        out = set()
        for t in self.graph():
            if t.kind == "SS":
                pkg, kind, _, short = t.type_name.split("::")
                out.add((t.name, f"{pkg}/{kind}/{short.rstrip('_')}"))
        return sorted(out)

    def server(self, name: str, type_name: str) -> Token | None:
        for t in self.graph():
            if t.kind == "SS" and t.name == name and t.type_name == type_name:
                return t
        return None

    def wait_for_service(self, name: str, type_name: str, timeout: float = 10.0) -> Token:
        deadline = time.monotonic() + timeout
        ev = threading.Event()
        while True:
            t = self.server(name, type_name)
            if t is not None:
                return t
            if time.monotonic() > deadline:
                raise AssertionError(f"no server {name} [{type_name}] within {timeout} s")
            ev.wait(0.05)

    def key(self, name: str, type_name: str, type_hash: str) -> str:
        return f"{self.domain}/{name.strip('/')}/{type_name}/{type_hash}"

    def call(
        self,
        key: str,
        payload: bytes,
        attach: bytes | str | None = "auto",
        timeout: float = 10.0,
    ) -> tuple[list[Any], int]:
        """Send one request as rmw_zenoh does; the replies (all of them) and the seq used."""
        seq = next(self._seq)
        att = attachment(seq, self.gid) if attach == "auto" else attach
        kw: dict[str, Any] = {} if att is None else {"attachment": att}
        replies = self.z.get(
            key,
            payload=payload,
            target=zenoh.QueryTarget.ALL_COMPLETE,
            consolidation=zenoh.ConsolidationMode.NONE,
            timeout=timeout,
            **kw,
        )
        return list(replies), seq

    def reaches(self, key: str) -> bool:
        """Whether an ALL_COMPLETE query on ``key`` has a matching (complete) queryable."""
        querier = self.z.declare_querier(key, target=zenoh.QueryTarget.ALL_COMPLETE)
        try:
            return bool(querier.matching_status.matching)
        finally:
            querier.undeclare()

"""Registered models shared between instances over zenoh: ``ik/v1/<model>/svc/definition``.

Every instance answers ``ik/v1/<model>/svc/definition`` (its fallback queryable, not complete, so
a query reaches every instance) with the record it holds for that id (``definition_reply.json``):
the registration and its hash, or that the model was unregistered, and when. A wildcard query
(``ik/v1/*/svc/definition``) gets one reply per record and instance.

An instance that starts while others run asks them (:func:`fetch`) after it has loaded its own
data directory and before it declares itself alive; per model id the newest record wins
(:func:`ik_service.wire.store.newest`), and every registration taken from another instance is
validated again here exactly as a register request is (structure checks, the capped child build,
the in-process build), because nothing received over the network is trusted. Why zenoh and not a
shared directory: instances on other machines (behind a router) see the same models, a peer's bad
or hostile record costs one child process, and no file system has to be shared or locked between
instances.
"""

from __future__ import annotations

import logging
import threading
import time
from typing import Any

import ik_schemas
import msgpack
import zenoh

from ik_service.errors import IKError
from ik_service.wire import codec
from ik_service.wire.store import BadRecord, Record

log = logging.getLogger("ik_service.wire.definitions")

PREFIX = "ik/v1"
WAIT_S = 1.0
"""How long a starting instance connected to something waits to see another instance [s]."""
TIMEOUT_S = 5.0
"""How long it waits for the other instances' definitions [s] (a frozen peer costs this)."""


def other_services(session: zenoh.Session) -> list[str]:
    """Zenoh ids of the service instances whose liveliness token is visible."""
    replies = session.liveliness().get(f"{PREFIX}/alive/service/*", timeout=1.0)
    return sorted(str(r.ok.key_expr).rsplit("/", 1)[-1] for r in replies if r.ok is not None)


def fetch(
    session: zenoh.Session, max_bytes: int, wait_s: float = WAIT_S, timeout_s: float = TIMEOUT_S
) -> tuple[list[str], list[Record]]:
    """The records every other reachable instance holds (checked: schema, model id, hash).

    Nothing is asked when the session is connected to no router and no peer. Otherwise this
    waits up to ``wait_s`` for another instance's liveliness token (declarations reach a peer
    behind a router a few milliseconds after it connects), then queries
    ``ik/v1/*/svc/definition`` with target ALL for up to ``timeout_s``. A reply that fails a
    check is skipped with a log line.

    Args:
        session: this instance's zenoh session (before this instance declares its own token).
        max_bytes: largest reply payload accepted [bytes].
        wait_s: see above [s].
        timeout_s: see above [s].

    Returns:
        The zenoh ids of the instances seen, and their records (possibly several per model id).
    """
    info = session.info
    if not list(info.routers_zid()) and not list(info.peers_zid()):
        return [], []
    deadline = time.monotonic() + wait_s
    pause = threading.Event()
    while not (seen := other_services(session)):
        if time.monotonic() > deadline:
            return [], []
        pause.wait(0.01)
    validate = ik_schemas.validator("definition_reply")
    records: list[Record] = []
    replies = session.get(
        f"{PREFIX}/*/svc/definition",
        payload=msgpack.packb({"v": codec.VERSION}),
        target=zenoh.QueryTarget.ALL,
        consolidation=zenoh.ConsolidationMode.NONE,
        timeout=timeout_s,
    )
    for reply in replies:
        if reply.ok is None:
            continue
        key = str(reply.ok.key_expr)
        try:
            message: Any = codec.decode(reply.ok.payload.to_bytes(), max_bytes)
            validate(message)
            if message.get("error_code") != 1:
                continue
            parts = key.split("/")
            records.append(Record.from_wire(message, parts[2] if len(parts) == 5 else ""))
        except (codec.Undecodable, IKError, ik_schemas.JsonSchemaValueException, BadRecord) as exc:
            log.error(
                "definition from another instance skipped",
                extra={"key": key, "reason": f"{type(exc).__name__}: {exc}"},
            )
    return seen, records


__all__ = ["TIMEOUT_S", "WAIT_S", "fetch", "other_services"]

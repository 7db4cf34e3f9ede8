"""Registered models shared between instances over zenoh: ``<prefix>/<model>/svc/definition``.

Every instance answers ``<prefix>/<model>/svc/definition`` (its fallback queryable, not complete, so
a query reaches every instance) with the record it holds for that id (``definition_reply.json``):
the registration and its hash, or that the model was unregistered, and when. A wildcard query
(``<prefix>/*/svc/definition``) gets one reply per record and instance.

An instance that starts while others run asks them (:func:`fetch`) after it has loaded its own
data directory and before it declares itself alive; per model id the newest record wins
(:func:`ik_service.wire.records.newest`), and every registration taken from another instance is
validated again here exactly as a register request is (structure checks, the capped child build,
the in-process build), because nothing received over the network is trusted. Why zenoh and not a
shared directory: instances on other machines (behind a router) see the same models, a peer's bad
or hostile record costs one child process, and no file system has to be shared or locked between
instances.

``<prefix>`` is :data:`ik_contract.keys.PREFIX`; :mod:`ik_contract.keys` builds every key.
"""

from __future__ import annotations

import logging
import threading
import time
from typing import Any

import ik_contract
import zenoh
from ik_contract import keys
from ik_contract.codes import Code

from ik_service.errors import IKError, ModelNotFound, ModelReadOnly
from ik_service.models import Registry
from ik_service.wire import codec, queries
from ik_service.wire.records import BadRecord, Record
from ik_service.wire.store import Store

log = logging.getLogger("ik_service.wire.definitions")

WAIT_S = 1.0
"""How long a starting instance connected to something waits to see another instance [s]."""
TIMEOUT_S = 5.0
"""How long it waits for the other instances' definitions [s] (a frozen peer costs this)."""


def other_services(session: zenoh.Session) -> list[str]:
    """Zenoh ids of the service instances whose liveliness token is visible."""
    replies = session.liveliness().get(keys.service_alive(), timeout=1.0)
    return sorted(str(r.ok.key_expr).rsplit("/", 1)[-1] for r in replies if r.ok is not None)


def fetch(
    session: zenoh.Session, max_bytes: int, wait_s: float = WAIT_S, timeout_s: float = TIMEOUT_S
) -> tuple[list[str], list[Record]]:
    """The records every other reachable instance holds (checked: schema, model id, hash).

    Nothing is asked when the session is connected to no router and no peer. Otherwise this
    waits up to ``wait_s`` for another instance's liveliness token (declarations reach a peer
    behind a router a few milliseconds after it connects), then queries
    ``<prefix>/*/svc/definition`` with target ALL for up to ``timeout_s``. A reply that fails a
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
    validate = ik_contract.validator("definition_reply")
    records: list[Record] = []
    replies = session.get(
        keys.svc("*", "definition"),
        payload=codec.encode({"v": codec.VERSION}),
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
            if message.get("error_code") != Code.SUCCESS:
                continue
            parsed = keys.parse_svc(key)
            records.append(Record.from_wire(message, parsed[0] if parsed else ""))
        except (codec.Undecodable, IKError, ik_contract.JsonSchemaValueException, BadRecord) as exc:
            log.error(
                "definition from another instance skipped",
                extra={"key": key, "reason": f"{type(exc).__name__}: {exc}"},
            )
    return seen, records


def answer(
    query: zenoh.Query,
    key: str,
    request: dict[str, Any],
    store: Store,
    registry: Registry,
    presets: frozenset[str],
    zid: str,
) -> None:
    """Answer ``<prefix>/<model or *>/svc/definition``: one reply per matching record.

    A concrete model id with no record gets one error reply (a preset: MODEL_READ_ONLY, else
    INVALID_GROUP_NAME); a wildcard query with no match gets none (other instances answer).
    """
    rid = request.get("request_id")
    wanted = zenoh.KeyExpr(key)
    sent = 0
    try:
        for rec in store.records():
            if rec.registered and (rec.model not in registry or rec.model in presets):
                continue  # not served here (it failed to load)
            rkey = zenoh.KeyExpr(keys.svc(rec.model, "definition"))
            if wanted.intersects(rkey):
                body = codec.body(rid, Code.SUCCESS, "", **rec.to_wire(), service=zid)
                query.reply(rkey, codec.encode(body), encoding=queries.ENCODING)
                sent += 1
        parsed = keys.parse_svc(key)
        if not sent and parsed is not None:
            model = parsed[0]
            exc: IKError = (
                ModelReadOnly(model, "sent as a definition")
                if model in presets
                else ModelNotFound(model, [m for m in registry.ids() if m not in presets])
            )
            query.reply(query.key_expr, codec.encode(codec.error_body(rid, exc)),
                        encoding=queries.ENCODING)  # fmt: skip
    finally:
        query.drop()


__all__ = ["TIMEOUT_S", "WAIT_S", "answer", "fetch", "other_services"]

"""Answering zenoh queries: exactly one reply each, whatever happens.

:func:`request` decodes and checks a query's payload (answering the query itself when that
fails), :func:`reply` and :func:`reply_bytes` send the one reply and finalise the query, and
:func:`guard` wraps a handler so that no exception escapes into zenoh and a failing handler still
answers. Bytes that are not msgpack are the one case answered with ``reply_err``.

At debug level every answered query gets a request line (:func:`ik_service.wire.oplog.request_line`:
key, ``request_id``, time from arrival to reply, the reply's ``error_name``); otherwise nothing
is timed or decoded for it.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from typing import Any

import msgpack
import zenoh
from ik_contract.codes import Code

from ik_service.errors import IKError, TooLarge
from ik_service.wire import codec
from ik_service.wire.oplog import request_line, requests_log

log = logging.getLogger("ik_service.wire.queries")

ENCODING = zenoh.Encoding(codec.ENCODING)

_ARRIVED: dict[int, int] = {}
"""``id(query) -> arrival [ns]`` of the queries not answered yet (only at debug level)."""

_MAX_PENDING = 10_000

ANSWERED: Any = object()
"""What :func:`decode` returns once it answered the query itself (msgpack ``nil`` is None)."""


def payload_of(query: zenoh.Query) -> bytes:
    """The query's payload bytes (empty when it has none)."""
    payload = query.payload
    return b"" if payload is None else payload.to_bytes()


def reply(query: zenoh.Query, fields: dict[str, Any], key: Any = None) -> None:
    """Send one msgpack reply map and finalise the query."""
    reply_bytes(query, key, codec.encode(fields))


def reply_bytes(query: zenoh.Query, key: Any, payload: bytes) -> None:
    """Send one encoded reply (on ``key``, default the query's own) and finalise the query."""
    t0 = _ARRIVED.pop(id(query), None) if _ARRIVED else None
    name = str(query.key_expr) if t0 is not None else ""  # unreadable once dropped
    try:
        query.reply(key if key is not None else query.key_expr, payload, encoding=ENCODING,
                    express=True)  # fmt: skip
    finally:
        query.drop()
        if t0 is not None:
            _log_answered(name, t0, payload)


def _log_answered(key: str, t0: int, payload: bytes) -> None:
    """The request line of an answered query (debug level; see the module docstring)."""
    try:
        fields = msgpack.unpackb(payload, raw=False)
        rid, outcome = fields.get("request_id"), str(fields.get("error_name"))
        extra = {k: fields[k] for k in ("status", "solved", "session") if k in fields}
    except Exception:  # a reply the service built: never expected, never fatal
        rid, outcome, extra = None, "?", {}
    request_line(key, rid, t0, outcome, **extra)


def reply_undecodable(query: zenoh.Query, exc: Exception) -> None:
    """Answer bytes that are not msgpack: ``reply_err`` with the envelope (MALFORMED_REQUEST)."""
    t0 = _ARRIVED.pop(id(query), None) if _ARRIVED else None
    name = str(query.key_expr) if t0 is not None else ""
    try:
        query.reply_err(codec.encode(codec.body(None, Code.MALFORMED_REQUEST, str(exc))))
    finally:
        query.drop()
        if t0 is not None:
            request_line(name, None, t0, "MALFORMED_REQUEST", undecodable=True)


def decode(
    query: zenoh.Query, max_bytes: int, raw: bytes | None = None, allow_empty: bool = True
) -> Any:
    """The decoded payload of a query, or :data:`ANSWERED` once the query is answered.

    The query is answered (MALFORMED_REQUEST or TOO_LARGE) when its payload is not msgpack or
    over ``max_bytes``. An empty payload decodes to ``{}`` when ``allow_empty``, else it is
    undecodable.
    """
    data = payload_of(query) if raw is None else raw
    if not data and allow_empty:
        return {}
    try:
        return codec.decode(data, max_bytes)
    except codec.Undecodable as exc:
        reply_undecodable(query, exc)
    except TooLarge as exc:
        reply(query, codec.error_body(None, exc))
    return ANSWERED


def request(
    query: zenoh.Query,
    schema: str,
    max_bytes: int,
    *,
    raw: bytes | None = None,
    defer: str | None = None,
    max_items: int | None = None,
    allow_empty: bool = False,
) -> dict[str, Any] | None:
    """Decode and check a query's request; answer the query and return None when it fails.

    Args:
        query: the query.
        schema: the request's schema name.
        max_bytes: largest payload accepted [bytes].
        raw: the payload, when the caller read it already.
        defer: a list field whose items after the first are checked later
            (:func:`ik_service.wire.codec.check`).
        max_items: most items of the ``defer`` list (TOO_LARGE past it, before any check).
        allow_empty: an empty payload is the request ``{"v": 1}`` (else it is undecodable).
    """
    data = payload_of(query) if raw is None else raw
    if not data and allow_empty:
        return {"v": codec.VERSION}
    message = decode(query, max_bytes, data, allow_empty=False)
    if message is ANSWERED:
        return None
    rid = codec.request_id_of(message)
    try:
        if defer is not None and max_items is not None and isinstance(message, dict):
            items = message.get(defer)
            if isinstance(items, list) and len(items) > max_items:
                raise TooLarge("batch", len(items), max_items)
        return codec.check(message, schema, defer)
    except IKError as exc:
        reply(query, codec.error_body(rid, exc))
        return None


def arrived(query: zenoh.Query) -> None:
    """Note a query's arrival for its request line (at debug level only; else nothing)."""
    if requests_log.isEnabledFor(logging.DEBUG):
        if len(_ARRIVED) > _MAX_PENDING:  # handlers that answer on their own (definitions)
            _ARRIVED.clear()
        _ARRIVED[id(query)] = time.monotonic_ns()


def guard(handler: Callable[..., None], *bound: Any) -> Callable[[zenoh.Query], None]:
    """``handler(query, *bound)`` as a zenoh callback: no exception escapes, every query answers."""

    def callback(query: zenoh.Query) -> None:
        arrived(query)
        try:
            handler(query, *bound)
        except Exception as exc:  # last line of defence: answer FAILURE, keep serving
            if not isinstance(exc, IKError):
                log.exception("handler failed for %s", query.key_expr)
            try:
                reply(query, codec.error_body(None, exc))
            except Exception:
                log.exception("could not answer %s", query.key_expr)

    return callback


__all__ = [
    "ANSWERED",
    "ENCODING",
    "arrived",
    "decode",
    "guard",
    "payload_of",
    "reply",
    "reply_bytes",
    "reply_undecodable",
    "request",
]

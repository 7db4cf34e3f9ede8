"""msgpack codec and validation at the edge: bytes -> checked request dict, reply dict -> bytes."""

from __future__ import annotations

from typing import Any

import ik_schemas
import msgpack

from ik_service.errors import IKError, MalformedRequest, TooLarge, UnsupportedVersion
from ik_service.wire.codes import Code, code_of

VERSION = ik_schemas.VERSION
ENCODING = "application/msgpack"


class Undecodable(Exception):
    """Bytes that are not msgpack (answered with ``reply_err``, the only case that is)."""


def decode(payload: bytes, max_bytes: int) -> Any:
    """Msgpack bytes -> Python object.

    Raises:
        TooLarge: if the payload is over ``max_bytes``.
        Undecodable: if it is not one complete msgpack object.
    """
    if len(payload) > max_bytes:
        raise TooLarge("request payload", len(payload), max_bytes)
    try:
        return msgpack.unpackb(payload, raw=False, strict_map_key=True)
    except Exception as exc:  # msgpack raises several unrelated types on bad input
        raise Undecodable(f"payload is not msgpack: {exc}") from None


MAX_REQUEST_ID = 128
"""Longest string ``request_id`` echoed [characters] (the schema's bound)."""


def request_id_of(message: Any) -> Any:
    """The request id to echo (None when absent, not a string or integer, or too long)."""
    if isinstance(message, dict):
        rid = message.get("request_id")
        if isinstance(rid, int) and not isinstance(rid, bool):
            return rid
        if isinstance(rid, str) and len(rid) <= MAX_REQUEST_ID:
            return rid
    return None


def check(message: Any, schema: str, defer: str | None = None) -> dict[str, Any]:
    """Check the version, then the message against its schema.

    Args:
        message: the decoded request.
        schema: schema name.
        defer: a list field whose items after the first are checked later (the batch ``targets``:
            the workers check their own chunk, in parallel); everything else is checked here.

    Raises:
        UnsupportedVersion: if ``v`` is present and not 1.
        MalformedRequest: if the message is not a map or does not match the schema.
    """
    if not isinstance(message, dict):
        raise MalformedRequest(f"request must be a msgpack map, got {type(message).__name__}")
    if "v" in message and message["v"] != VERSION:
        raise UnsupportedVersion(message["v"], [VERSION])
    checked = message
    if defer is not None:
        items = message.get(defer)
        if isinstance(items, list) and len(items) > 1:
            checked = dict(message)
            checked[defer] = items[:1]
    try:
        ik_schemas.validator(schema)(checked)
    except ik_schemas.JsonSchemaValueException as exc:
        path = ik_schemas.error_path(exc)
        hint = ""
        definition = exc.definition if isinstance(exc.definition, dict) else {}
        if exc.rule in ("anyOf", "oneOf") and definition.get("description"):
            hint = f": {definition['description']}"
        raise MalformedRequest(f"{exc.message}{hint} (schema {schema})", path) from None
    return message


def body(
    request_id: Any, code: Code = Code.SUCCESS, message: str = "", **fields: Any
) -> dict[str, Any]:
    """A reply map with the envelope fields first."""
    out: dict[str, Any] = {
        "v": VERSION,
        "request_id": request_id,
        "error_code": int(code),
        "error_name": code.name,
        "message": message,
    }
    out.update(fields)
    return out


def error_body(request_id: Any, exc: BaseException) -> dict[str, Any]:
    """The reply map for an exception (code from the one table; FAILURE for the unexpected)."""
    code = code_of(exc)
    if isinstance(exc, IKError):
        extra: dict[str, Any] = {}
        if isinstance(exc, MalformedRequest) and exc.path:
            extra["path"] = exc.path
        return body(request_id, code, exc.message, **extra)
    return body(request_id, Code.FAILURE, f"internal error: {type(exc).__name__}: {exc}")


def encode(reply: dict[str, Any]) -> bytes:
    """Reply map -> msgpack bytes."""
    out: bytes = msgpack.packb(reply, use_bin_type=True)
    return out


__all__ = [
    "ENCODING",
    "VERSION",
    "Undecodable",
    "body",
    "check",
    "decode",
    "encode",
    "error_body",
    "request_id_of",
]

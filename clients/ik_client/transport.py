"""One query, one reply map: how the client sends a request and reads what comes back.

Both :class:`~ik_client.client.IKClient` and the streaming sessions go through here. A reply is
a msgpack map with ``error_code``, ``error_name`` and ``message``; a ``reply_err`` means the
service could not decode the request bytes; zenoh's own ``Timeout`` error reply means none came.
"""

from __future__ import annotations

import contextlib
import itertools
import time
from collections.abc import Iterator, Mapping
from typing import Any

import ik_contract
import msgpack
import zenoh
from ik_contract.codes import Code
from ik_contract.zconfig import zenoh_detail

from ik_client.diagnose import no_reply_error
from ik_client.errors import ProtocolError, TransportError, error_for

ENCODING = zenoh.Encoding("application/msgpack")
"""The encoding of every request and reply."""

TIMEOUT = b"Timeout"
"""Payload of the error reply zenoh itself delivers when a query times out."""


@contextlib.contextmanager
def zenoh_errors(what: str) -> Iterator[None]:
    """Turn a ``zenoh.ZError`` raised inside the block into a one-line :class:`TransportError`.

    Args:
        what: what was being done, for the message (e.g. ``"query ik/v1/panda/svc/solve"``).
    """
    try:
        yield
    except zenoh.ZError as exc:
        raise TransportError(f"{what}: zenoh failed: {zenoh_detail(exc)}") from exc


def envelope(body: Mapping[str, Any], request_id: Any = None) -> bytes:
    """A request's bytes: ``body`` with the protocol version ``v`` (and ``request_id``) added."""
    msg: dict[str, Any] = {"v": ik_contract.VERSION}
    if request_id is not None:
        msg["request_id"] = request_id
    msg.update(body)
    return msgpack.packb(msg, use_bin_type=True)


def is_timeout(reply: Any) -> bool:
    """True for the error reply zenoh itself delivers when a query times out."""
    return reply.ok is None and reply.err is not None and reply.err.payload.to_bytes() == TIMEOUT


def decode_reply(key: str, reply: Any) -> dict[str, Any]:
    """The reply map of one zenoh reply, whatever its code.

    Raises:
        ProtocolError: a ``reply_err`` (the service rejected the request bytes; its message is
            quoted), bytes that are not msgpack, or a map without ``error_code``.
    """
    if reply.ok is None:
        text = reply.err.payload.to_bytes() if reply.err is not None else b""
        try:
            detail = msgpack.unpackb(text, raw=False).get("message", text)
        except Exception:
            detail = text
        raise ProtocolError(f"{key}: service rejected the request bytes: {detail}")
    try:
        out = msgpack.unpackb(reply.ok.payload.to_bytes(), raw=False)
    except Exception as exc:
        raise ProtocolError(f"{key}: reply is not msgpack: {exc}") from exc
    if not isinstance(out, dict) or "error_code" not in out:
        raise ProtocolError(f"{key}: reply is not a v{ik_contract.VERSION} reply map")
    return out


def succeeded(reply: dict[str, Any]) -> dict[str, Any]:
    """``reply`` when its code is SUCCESS; else raise its typed :class:`ServiceError`."""
    if reply.get("error_code") != Code.SUCCESS:
        raise error_for(reply)
    return reply


def request(
    z: zenoh.Session, key: str, body: Mapping[str, Any], timeout: float = 5.0
) -> dict[str, Any]:
    """Send one query on a plain zenoh session and return its SUCCESS reply map.

    Raises:
        ServiceError: (a typed subclass) unless the reply is SUCCESS.
        ServiceTimeoutError: no reply within ``timeout`` [s].
        AccessDeniedError: no reply at once although the service is alive and serves ``key``
            (how zenoh reports a query that an access control list denies).
        NoServiceError: no service is alive, or none serves ``key``.
        ProtocolError: undecodable reply, or the service rejected the bytes.
    """
    t0 = time.monotonic()
    with zenoh_errors(f"query {key}"):
        for reply in z.get(key, payload=envelope(body), encoding=ENCODING, timeout=timeout):
            if not is_timeout(reply):
                return succeeded(decode_reply(key, reply))
        raise no_reply_error(z, key, time.monotonic() - t0, timeout)


class Queriers:
    """Declared zenoh queriers, one per ``(key, timeout)``, and the queries sent through them.

    Each query carries the querier's entity id and a sequence number as ``source_info``, so the
    service can tell clients apart (fair sharing of its workers). At most ``max_cached``
    queriers are kept (all are undeclared when more are needed).

    Args:
        z: the open zenoh session.
        where: the endpoints, for the message of a query without a reply.
        max_cached: most queriers kept.
    """

    def __init__(self, z: zenoh.Session, where: str, max_cached: int = 256) -> None:
        self.z = z
        self.where = where
        self.max_cached = max_cached
        self._queriers: dict[tuple[str, float], Any] = {}
        self._sn = itertools.count(1)

    def ask(self, key: str, payload: bytes, timeout: float) -> dict[str, Any]:
        """Send one query and return the first reply map, whatever its code.

        Raises:
            NoServiceError, AccessDeniedError, ServiceTimeoutError: no reply (see
                :func:`ik_client.diagnose.no_reply_error`).
            ProtocolError: see :func:`decode_reply`.
        """
        with zenoh_errors(f"query {key}"):
            querier = self._querier(key, round(timeout, 3))
            t0 = time.monotonic()
            info = zenoh.SourceInfo(querier.id, next(self._sn))
            for reply in querier.get(payload=payload, encoding=ENCODING, source_info=info):
                if not is_timeout(reply):
                    return decode_reply(key, reply)
            elapsed = time.monotonic() - t0
            raise no_reply_error(self.z, key, elapsed, timeout, querier, self.where)

    def _querier(self, key: str, timeout: float) -> Any:
        querier = self._queriers.get((key, timeout))
        if querier is None:
            if len(self._queriers) >= self.max_cached:
                self.close()
            querier = self.z.declare_querier(
                key,
                target=zenoh.QueryTarget.BEST_MATCHING,
                consolidation=zenoh.ConsolidationMode.NONE,
                timeout=timeout,
                express=True,
            )
            self._queriers[(key, timeout)] = querier
        return querier

    def close(self) -> None:
        """Undeclare every querier."""
        for querier in self._queriers.values():
            querier.undeclare()
        self._queriers.clear()


__all__ = [
    "ENCODING",
    "TIMEOUT",
    "Queriers",
    "decode_reply",
    "envelope",
    "is_timeout",
    "request",
    "succeeded",
    "zenoh_errors",
]

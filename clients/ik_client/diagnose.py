"""Why a zenoh request got nothing: no service, a slow service, a denial, or a refused link.

zenoh reports none of these as such: a query that an access control list (ACL) denies, or whose
reply it denies, simply ends at once with zero replies (the router sends the final reply itself);
a link the router refuses (no client certificate, another CA, wrong password) fails to open like
an unreachable endpoint. What the client can observe, and how this module reads it:

| observed | error |
|---|---|
| no service liveliness token ``ik/v1/alive/service/*`` | :class:`NoServiceError` |
| a token, no queryable matching the key | :class:`NoServiceError` (nothing serves the key) |
| a token, a matching queryable, zero replies before the timeout | :class:`AccessDeniedError` |
| a token, a matching queryable, the timeout ran out | :class:`ServiceTimeoutError` |
| ``zenoh.open`` fails, a TLS file unreadable | :class:`ConnectError` naming the file |
| ``zenoh.open`` fails, the endpoint accepts TCP | :class:`ConnectError`: link refused |
| ``zenoh.open`` fails, nothing accepts TCP | :class:`ConnectError`: nothing listens |

The inference holds because ik-service answers every concrete key under ``ik/v1/<model>/svc/``
(an unknown model or endpoint gets an error code) and declares its token once it serves. It needs
the ACL to let the client see the service's token and queryable declarations (the profile in
``docker/secure/`` does); an ACL that hides them makes a denial look like :class:`NoServiceError`.
"""

from __future__ import annotations

import json
import os
import re
import socket
import threading
import time
from typing import Any

import zenoh

from ik_client.errors import (
    AccessDeniedError,
    ConnectError,
    NoServiceError,
    ServiceTimeoutError,
    TransportError,
)

ALIVE = "ik/v1/alive/service/*"
EARLY = 0.9
"""A query that ended before this fraction of its timeout ended by itself (zenoh's final reply)."""


def alive_services(z: zenoh.Session, timeout: float = 1.0) -> list[str]:
    """Zenoh ids of the service instances seen alive (tokens ``ik/v1/alive/service/<zid>``)."""
    replies = z.liveliness().get(ALIVE, timeout=timeout)
    return sorted({str(r.ok.key_expr).rsplit("/", 1)[-1] for r in replies if r.ok is not None})


def query_matches(querier: Any, wait_s: float = 0.0) -> bool:
    """Whether a queryable matching the querier's key is declared (waiting up to ``wait_s`` [s]).

    A new querier learns the matching queryables from its router a few milliseconds after it is
    declared, hence the bounded wait. Behind an access control list, only the declarations the
    list lets through count.
    """
    deadline = time.monotonic() + wait_s
    pause = threading.Event()
    while not querier.matching_status.matching:
        if time.monotonic() >= deadline:
            return False
        pause.wait(0.005)
    return True


def no_reply_error(
    z: zenoh.Session,
    key: str,
    elapsed: float,
    timeout: float,
    querier: Any = None,
    where: str = "the configured endpoints",
) -> TransportError:
    """The error for a query on ``key`` that got no reply after ``elapsed`` of ``timeout`` [s].

    - no service liveliness token visible: :class:`NoServiceError`;
    - the query ended early (zenoh's final reply came before the timeout) and a queryable matching
      ``key`` is declared: :class:`AccessDeniedError`; a zenoh ACL that denies a query (or its
      reply) answers it at once with zero replies, and a reachable ik-service answers every
      concrete key under ``ik/v1/<model>/svc/`` (unknown models and endpoints with an error code);
    - no matching queryable: :class:`NoServiceError` (nothing serves this key);
    - the timeout ran out with a queryable matching: :class:`ServiceTimeoutError`.

    Args:
        z: the zenoh session that queried.
        key: the key expression queried.
        elapsed: time the query took [s].
        timeout: its timeout [s].
        querier: the querier used, if any (else one is declared here to read the matching status).
        where: the endpoints, for the message.
    """
    early = elapsed < EARLY * timeout
    own = querier is None
    if own:
        querier = z.declare_querier(key, timeout=max(timeout, 0.001))
    try:
        matching = query_matches(querier, 0.25 if early or own else 0.0)
    finally:
        if own:
            querier.undeclare()
    if not early and matching:
        return ServiceTimeoutError(
            f"{key}: a service is up but gave no answer within {timeout:g} s"
        )
    alive = alive_services(z, timeout=min(1.0, max(timeout, 0.05)))
    if not alive:
        return NoServiceError(f"no IK service is reachable at {where}; start ik-service")
    if early and matching:
        return AccessDeniedError(
            f"{key}: access denied, most likely by the zenoh router's access control list: the "
            f"query ended after {elapsed * 1e3:.0f} ms with no reply although a service is alive "
            f"({', '.join(alive)}) and serves this key. This client's certificate or user has no "
            "right to query it (SECURITY.md lists the roles), or the service may not answer it.",
            key,
            tuple(alive),
        )
    return NoServiceError(
        f"no service instance answers {key} (services alive: {alive}); behind a router with an"
        " access control list, the list may also hide the queryable from this client"
    )


def _endpoints(conf: zenoh.Config) -> list[str]:
    """The connect endpoints of a zenoh config (a list, or lists per mode)."""
    try:
        value = json.loads(conf.get_json("connect/endpoints"))
    except Exception:
        return []
    if isinstance(value, dict):
        return [str(e) for v in value.values() for e in (v or [])]
    return [str(e) for e in value or []]


def _tcp_reachable(endpoint: str, timeout: float = 0.5) -> bool | None:
    """Whether a TCP connection to a ``tcp/``, ``tls/`` or ``ws/`` endpoint succeeds (else None)."""
    proto, _, rest = endpoint.partition("/")
    if proto not in ("tcp", "tls", "ws"):
        return None
    host, sep, port = rest.split("#", 1)[0].split("?", 1)[0].rpartition(":")
    if not sep or not port.isdigit():
        return None
    try:
        with socket.create_connection((host.strip("[]"), int(port)), timeout=timeout):
            return True
    except OSError:
        return False


TLS_FILES = (
    "root_ca_certificate",
    "connect_certificate",
    "connect_private_key",
    "listen_certificate",
    "listen_private_key",
)
"""The ``transport/link/tls`` settings that name files."""


def _unreadable_tls_files(conf: zenoh.Config) -> list[str]:
    """``setting: path`` for each TLS file the config names that cannot be read."""
    out = []
    for name in TLS_FILES:
        try:
            path = json.loads(conf.get_json(f"transport/link/tls/{name}"))
        except Exception:
            continue
        if isinstance(path, str) and path and not os.access(path, os.R_OK):
            out.append(f"transport/link/tls/{name}: {path}")
    return out


def connect_error(conf: zenoh.Config, exc: Exception | str) -> ConnectError:
    """The :class:`ConnectError` of a failed ``zenoh.open`` (checks TLS files, probes over TCP)."""
    detail = re.sub(r"\s+at \S+\.rs:\d+\.?$", "", str(exc).strip())  # drop zenoh's source line
    missing = _unreadable_tls_files(conf)
    if missing:
        return ConnectError(
            f"could not open a zenoh session: cannot read {'; '.join(missing)} (zenoh: {detail})"
        )
    endpoints = _endpoints(conf)
    where = ", ".join(endpoints) or "the configured endpoints"
    probes = [_tcp_reachable(e) for e in endpoints]
    if any(p is True for p in probes):
        return ConnectError(
            f"could not open a zenoh session: {where} accepts TCP connections but refused the "
            "zenoh link. With TLS client certificates or user/password (SECURITY.md) the router "
            "did not accept this client's credentials: no certificate, one from another CA or "
            "expired, a router name the certificate does not match, a wrong password; or tcp/ "
            f"was used against a tls/ listener (zenoh: {detail})"
        )
    if probes and all(p is False for p in probes):
        return ConnectError(
            f"could not open a zenoh session: nothing accepts connections at {where}; start the"
            f" router or ik-service there, or check --connect (zenoh: {detail})"
        )
    return ConnectError(f"could not open a zenoh session with {where}: {detail}")


__all__ = [
    "EARLY",
    "alive_services",
    "connect_error",
    "no_reply_error",
    "query_matches",
]

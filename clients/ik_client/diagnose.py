"""Why a zenoh request got nothing: no service, a slow service, a denial, or a refused link.

zenoh reports none of these as such: a query that an access control list (ACL) denies, or whose
reply it denies, simply ends at once with zero replies (the router sends the final reply itself);
a link the router refuses (no client certificate, another CA, wrong password) fails to open like
an unreachable endpoint. What the client can observe, and how this module reads it:

| observed | error |
|---|---|
| no service liveliness token ``<prefix>/alive/service/*`` | :class:`NoServiceError` |
| a token, no queryable matching the key | :class:`NoServiceError` (nothing serves the key) |
| a token, a matching queryable, zero replies before the timeout | :class:`AccessDeniedError` |
| a token, a matching queryable, the timeout ran out | :class:`ServiceTimeoutError` |
| ``zenoh.open`` fails, a TLS file unreadable | :class:`ConnectError` naming the file |
| ``zenoh.open`` fails, the endpoint accepts TCP | :class:`ConnectError`: link refused |
| ``zenoh.open`` fails, nothing accepts TCP | :class:`ConnectError`: nothing listens |

The inference holds because ik-service answers every concrete key under ``<prefix>/<model>/svc/``
(an unknown model or endpoint gets an error code) and declares its token once it serves. It needs
the ACL to let the client see the service's token and queryable declarations (the profile in
``docker/secure/`` does); an ACL that hides them makes a denial look like :class:`NoServiceError`.

``<prefix>`` is :data:`ik_contract.keys.PREFIX`; :mod:`ik_contract.keys` builds every key.
"""

from __future__ import annotations

import threading
import time
from typing import Any

import zenoh
from ik_contract import keys
from ik_contract.zconfig import connect_problem

from ik_client.errors import (
    AccessDeniedError,
    ConnectError,
    NoServiceError,
    ServiceTimeoutError,
    TransportError,
)

ALIVE = keys.service_alive("*")
EARLY = 0.9
"""A query that ended before this fraction of its timeout ended by itself (zenoh's final reply)."""


def alive_services(z: zenoh.Session, timeout: float = 1.0) -> list[str]:
    """Zenoh ids of the service instances seen alive (tokens ``<prefix>/alive/service/<zid>``)."""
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
      concrete key under ``<prefix>/<model>/svc/`` (unknown models and endpoints with an error
      code);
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


def connect_error(conf: zenoh.Config, exc: Exception | str) -> ConnectError:
    """The :class:`ConnectError` of a failed ``zenoh.open``.

    The message is :func:`ik_contract.zconfig.connect_problem`'s.
    """
    return ConnectError(connect_problem(conf, exc))


__all__ = [
    "EARLY",
    "alive_services",
    "connect_error",
    "no_reply_error",
    "query_matches",
]

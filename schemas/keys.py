"""The key expressions of the wire contract (one place; the service and the client build keys here).

``<model>`` is a model id (``[a-z0-9_-]{1,64}``), ``<sid>`` a session id, ``<zid>`` a zenoh id.

| key | what |
|---|---|
| ``ik/v1/<model>/svc/<endpoint>`` | queries: ``info``, ``fk``, ``solve``, ``scene``, ``register``, ``unregister``, ``definition``, ``session/open``, ``session/close``, ``session/update`` |
| ``ik/v1/<model>/svc/<endpoint>/@<zid>`` | ``fk`` and ``solve`` of one instance (the verbatim ``@<zid>`` chunk: wildcards never match it) |
| ``ik/v1/<model>/sess/<sid>/<stream>`` | session streams: ``target``, ``state`` (clients publish), ``ref``, ``status`` (the service publishes) |
| ``ik/v1/<model>/sess/<sid>/alive/<digest>`` | liveliness token of the client that opened a session |
| ``ik/v1/alive/service/<zid>`` | liveliness token of each service instance |
| ``ik/v1/alive/client/<zid>`` | liveliness token of an ``IKClient`` (its waiting work is cancelled when it vanishes) |
"""  # noqa: E501

from __future__ import annotations

PREFIX = "ik/v1"
"""Root of every key of this contract version."""

QUERIES = ("info", "fk", "solve")
"""Per-model queries answered by the model's own (complete) queryables."""

INSTANCE_QUERIES = ("fk", "solve")
"""Per-model queries each instance also answers under its own id (:func:`instance_svc`)."""

SCENE = "scene"
"""The per-model scene query (``svc/scene``: add, remove, list, clear obstacles)."""

SESSION_QUERIES = ("open", "close", "update")
"""Session queries: ``svc/session/<kind>``."""

MODEL_QUERIES = ("register", "unregister", "definition")
"""Queries about a model's registration (answered for any id, registered or not)."""

STREAMS = ("target", "state", "ref", "status")
"""The streams of a session (plus its client's liveliness token ``alive/<digest>``)."""

SERVICE_ALIVE = f"{PREFIX}/alive/service"
"""Prefix of the service instances' liveliness tokens."""

CLIENT_ALIVE = f"{PREFIX}/alive/client"
"""Prefix of the clients' liveliness tokens."""


def svc(model: str, endpoint: str) -> str:
    """``ik/v1/<model>/svc/<endpoint>`` (``model`` may be ``*`` for a listing)."""
    return f"{PREFIX}/{model}/svc/{endpoint}"


def instance_svc(model: str, endpoint: str, zid: str) -> str:
    """``ik/v1/<model>/svc/<endpoint>/@<zid>``: one instance's own queryable (fk, solve).

    ``@<zid>`` is a verbatim chunk: only a key with the same chunk matches it, so ``svc/**``
    listings and the fallback queryable never see these queries.
    """
    return f"{svc(model, endpoint)}/@{zid}"


def instance_of(key: str) -> str | None:
    """The ``<zid>`` of an instance-addressed key (:func:`instance_svc`), else None."""
    last = key.rsplit("/", 1)[-1]
    return last[1:] if last.startswith("@") and len(last) > 1 else None


def session_query(model: str, kind: str) -> str:
    """``ik/v1/<model>/svc/session/<kind>`` (``open``, ``close``, ``update``)."""
    return f"{PREFIX}/{model}/svc/session/{kind}"


def any_svc() -> str:
    """Every query key of every model: ``ik/v1/*/svc/**``."""
    return f"{PREFIX}/*/svc/**"


def session_prefix(model: str, sid: str) -> str:
    """``ik/v1/<model>/sess/<sid>``: the root of one session's streams."""
    return f"{PREFIX}/{model}/sess/{sid}"


def stream(model: str, sid: str, name: str) -> str:
    """``ik/v1/<model>/sess/<sid>/<name>`` (``sid`` may be ``*``: every session of a model)."""
    return f"{session_prefix(model, sid)}/{name}"


def session_alive(model: str, sid: str, digest: str) -> str:
    """The liveliness key of a session's client: ``.../sess/<sid>/alive/<digest>``."""
    return f"{session_prefix(model, sid)}/alive/{digest}"


def service_alive(zid: str = "*") -> str:
    """``ik/v1/alive/service/<zid>`` (``*``: every instance)."""
    return f"{SERVICE_ALIVE}/{zid}"


def client_alive(zid: str = "*") -> str:
    """``ik/v1/alive/client/<zid>`` (``*``: every client)."""
    return f"{CLIENT_ALIVE}/{zid}"


def parse_svc(key: str) -> tuple[str, str] | None:
    """``(model, endpoint)`` of a concrete ``ik/v1/<model>/svc/<endpoint...>`` key, else None.

    ``endpoint`` keeps its slashes (``session/open``); a key with a wildcard chunk gives None.
    """
    parts = key.split("/")
    if len(parts) < 5 or "/".join(parts[:2]) != PREFIX or parts[3] != "svc":
        return None
    if any("*" in p or "$" in p for p in parts):
        return None
    return parts[2], "/".join(parts[4:])


__all__ = [
    "CLIENT_ALIVE",
    "INSTANCE_QUERIES",
    "MODEL_QUERIES",
    "PREFIX",
    "QUERIES",
    "SCENE",
    "SERVICE_ALIVE",
    "SESSION_QUERIES",
    "STREAMS",
    "any_svc",
    "client_alive",
    "instance_of",
    "instance_svc",
    "parse_svc",
    "service_alive",
    "session_alive",
    "session_prefix",
    "session_query",
    "stream",
    "svc",
]

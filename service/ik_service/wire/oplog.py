"""What an operator reads in the log: endpoints, the first-start compile, requests, sessions.

Where the service listens and connects, the first-start compile of the kernels, one line per
request (debug) and per session open and close (info). Every line is a JSON object
(:mod:`ik_service.wire.logs`); the fields named here are its
``extra`` keys. Durations are in seconds (``*_s``) or milliseconds (``*_ms``) as named.
"""

from __future__ import annotations

import json
import logging
import time
from typing import Any

import zenoh

log = logging.getLogger("ik_service")
requests_log = logging.getLogger("ik_service.requests")
"""Request lines, at debug level (``--log-level debug``)."""
sessions_log = logging.getLogger("ik_service.sessions")
"""Session open and close lines, at info level."""


def _config_value(conf: zenoh.Config, key: str) -> Any:
    try:
        return json.loads(conf.get_json(key))
    except Exception:  # a key the config does not have
        return None


def endpoints(conf: zenoh.Config) -> dict[str, Any]:
    """``mode``, ``listen`` and ``connect`` endpoints of a zenoh config (maps flattened)."""

    def flat(value: Any) -> list[str]:
        if isinstance(value, dict):
            return [str(e) for v in value.values() for e in (v or [])]
        return [str(e) for e in value or []]

    return {
        "mode": _config_value(conf, "mode") or "peer",
        "listen": flat(_config_value(conf, "listen/endpoints")),
        "connect": flat(_config_value(conf, "connect/endpoints")),
    }


def log_endpoints(conf: zenoh.Config) -> None:
    """One info line: where this instance listens and what it connects to."""
    where = endpoints(conf)
    listen = ", ".join(where["listen"]) or "nowhere"
    connect = ", ".join(where["connect"]) or "nothing"
    log.info(f"zenoh {where['mode']}: listening on {listen}; connecting to {connect}",
             extra=where)  # fmt: skip


def kernels_cold() -> bool:
    """Whether the solver's compiled kernel has no valid entry in numba's cache.

    That is a first start, or the code changed: starting then compiles it, which takes a while.
    """
    from ik_service.solver import kernel

    try:
        cache: Any = kernel.solve_chain._cache  # type: ignore[attr-defined]
        return not cache._cache_file._load_index()
    except Exception:  # numba's cache layout is not public: assume the worst
        return True


def compile_kernels_if_cold() -> float | None:
    """Compile the solver and session kernels now when the cache is cold; the seconds it took.

    A log line before and one after (with the duration); None when the cache was warm. Done
    before the workers start: they then load the compiled code instead of compiling it too.
    """
    if not kernels_cold():
        return None
    from ik_service.diffik.tick import warmup
    from ik_service.models import load_preset
    from ik_service.solver import IKSolver

    log.info("compiling solver kernels (first start)")
    t0 = time.monotonic()
    solver = IKSolver(load_preset("panda"), database_size=0)
    solver.warm_up([solver.robot.default_tip])
    warmup()
    took = time.monotonic() - t0
    log.info(f"compiled solver kernels in {took:.1f} s (cached for later starts)",
             extra={"compile_s": round(took, 3)})  # fmt: skip
    return took


def request_line(key: str, request_id: Any, t0_ns: int, outcome: str, **fields: Any) -> None:
    """One debug line per answered request.

    Fields: key, ``request_id``, duration, outcome (the reply's ``error_name``) and ``fields``.
    """
    if requests_log.isEnabledFor(logging.DEBUG):
        ms = (time.monotonic_ns() - t0_ns) / 1e6
        requests_log.debug(f"{key} {outcome} in {ms:.2f} ms", extra={
            "key": key, "request_id": request_id, "duration_ms": round(ms, 3),
            "outcome": outcome, **fields,
        })  # fmt: skip


__all__ = [
    "compile_kernels_if_cold",
    "endpoints",
    "kernels_cold",
    "log_endpoints",
    "request_line",
    "requests_log",
    "sessions_log",
]

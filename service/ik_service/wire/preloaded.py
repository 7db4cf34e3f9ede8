"""Imported by the workers' fork server (:mod:`ik_service.wire.forkserver`): the shared state.

On import, builds and warms the :class:`~ik_service.wire.worker.SolverState` the load spec in
``$IK_SERVICE_PRELOAD`` names, then ``gc.freeze()`` so the collector never writes to the pages
the forked workers share. Imported anywhere else without that variable, it builds nothing.
"""

from __future__ import annotations

import gc
import json
import logging
import os
from typing import Any

from ik_service.wire.forkserver import ENV, spec

log = logging.getLogger("ik_service.wire.preloaded")

STATE: Any = None
"""The warmed ``SolverState`` (None when nothing was preloaded or the load failed)."""
SPEC: str | None = None
"""The load spec ``STATE`` was built for."""


def _load() -> None:
    global STATE, SPEC
    raw = os.environ.get(ENV)
    if not raw:
        return
    try:
        d = json.loads(raw)
        from ik_service.wire.config import Limits
        from ik_service.wire.logs import setup_logging
        from ik_service.wire.worker import SolverState

        setup_logging(logging.getLevelName(d["level"]))
        STATE = SolverState(d["presets"], Limits(**d["limits"]))
        SPEC = spec(d["presets"], d["limits"], d["level"])
    except Exception:  # the workers then load by themselves (and report what fails)
        log.exception("the fork server could not preload the models")
        STATE = SPEC = None
    gc.freeze()


def take(presets: list[str] | None, limits: dict[str, Any], level: int) -> Any:
    """The preloaded state if it was built for exactly this spec (else None)."""
    return STATE if STATE is not None and spec(presets, limits, level) == SPEC else None


_load()

__all__ = ["SPEC", "STATE", "take"]

"""The workers' parent: a fork server that loads and warms every model once, before any fork.

Worker processes are forked from one server process (multiprocessing's ``forkserver``) that has
imported the solver stack and built a warmed :class:`~ik_service.wire.worker.SolverState`
(:mod:`ik_service.wire.preloaded`, imported by the server at its start). Each worker then shares
those pages copy-on-write with the server and its siblings: the imported libraries, the models,
the seed databases and the compiled kernels are in memory once, not once per worker, and a
replacement worker is ready as soon as it is forked. The server is single-threaded and holds no
zenoh session, so forking it is safe (the service process, with zenoh's threads, never forks).

:func:`start` launches the server (the service calls it first thing, so the server loads while
the service imports); :func:`context` is the multiprocessing context the pool spawns with. This
module imports nothing heavy.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
from typing import Any

ENV = "IK_SERVICE_PRELOAD"
"""Environment variable carrying the server's load spec (JSON: presets, limits, log level)."""
PRELOAD = "ik_service.wire.preloaded"
"""The module the server imports (building the shared state)."""


def spec(presets: list[str] | None, limits: dict[str, Any], level: int) -> str:
    """The JSON load spec of :data:`ENV`."""
    return json.dumps({"presets": presets, "limits": limits, "level": level}, sort_keys=True)


def start(presets: list[str] | None, limits: dict[str, Any], level: int) -> Any:
    """Start the fork server for these presets and limits (once per process; later calls no-op).

    Returns:
        The multiprocessing context to spawn workers with (``spawn`` where there is no fork
        server, or when one was started for another spec: the workers then load by themselves).
    """
    wanted = spec(presets, limits, level)
    if "forkserver" not in mp.get_all_start_methods():
        return mp.get_context("spawn")
    current = os.environ.get(ENV)
    if current is not None and current != wanted:
        return mp.get_context("spawn")  # a server for another spec runs: not reusable
    os.environ[ENV] = wanted
    ctx = mp.get_context("forkserver")
    ctx.set_forkserver_preload([PRELOAD])
    from multiprocessing import forkserver

    forkserver.ensure_running()
    return ctx


__all__ = ["ENV", "PRELOAD", "spec", "start"]

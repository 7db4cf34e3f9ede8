"""Rerun traces of solves and session ticks (the only service package that uses rerun).

Typical use in the service::

    from ik_service.trace import add_trace_arguments, tracer_from_args

    add_trace_arguments(parser)            # --rerun-save DIR, --rerun-connect [URL], --rerun-serve
    args = parser.parse_args()
    tracer = tracer_from_args(args, registry.get)   # None when tracing is off
    ...
    SessionManager(..., row_factory=tracer.row_factory, on_session_closed=tracer.end_session)
    tracer.log_solve(model_id, request_index, result, target)   # per solve (record=True)
    ...
    tracer.close()                         # flushes; the .rrd gets its footer

Modules, in the order a record travels:

- ``config``: the ``--rerun-*`` flags and :class:`TraceConfig` (no rerun);
- ``columns``: the control loop's buffer and the tick record -> column conversion (no rerun);
- ``tracer``: the logger thread that drains the buffers and dispatches to the views;
- ``views``: what one session, or the solves of one model, log (the entity layout);
- ``robot``: the robot in 3D, from its URDF through the SDK's loader and joint model;
- ``batches``: numpy columns sent as Rerun columns (the one place that knows Rerun's layout);
- ``blueprints``: the default layout in the viewer;
- ``recording`` and ``viewer``: a recording stream with its sinks, and the served web viewer.

rerun itself is imported lazily (by :mod:`ik_service.trace.tracer`), so importing this package
and building the parser do not load the SDK.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
from typing import TYPE_CHECKING

from ik_contract.zconfig import viewer_problem

from ik_service.trace.columns import TICK_FIELDS, RowBuffer, SessionColumns, columns_from_ticks
from ik_service.trace.config import (
    DEFAULT_CONNECT_URL,
    TraceConfig,
    add_trace_arguments,
    config_from_args,
)

if TYPE_CHECKING:
    from ik_service.trace.tracer import ModelLookup, Tracer


def tracer_from_args(args: argparse.Namespace, models: ModelLookup | None = None) -> Tracer | None:
    """Return a started :class:`~ik_service.trace.tracer.Tracer` for the ``--rerun-*`` flags.

    A ``--rerun-connect`` viewer that does not accept connections is logged as a warning that
    says what to do, and left out (tracing is off when it was the only sink): the SDK would
    otherwise retry it for the whole run and hold up the shutdown.

    Args:
        args: parsed arguments of a parser that :func:`add_trace_arguments` extended.
        models: model lookup (``registry.get``) to draw robots.

    Raises:
        InvalidOptions: if the flags are inconsistent.

    """
    config = config_from_args(args)
    if config.connect_url is not None:
        problem = viewer_problem(config.connect_url)
        if problem is not None:
            config = dataclasses.replace(config, connect_url=None)
            off = "" if config.enabled else "; tracing is off"
            logging.getLogger(__name__).warning(
                "tracing: %s, or write files with --rerun-save DIR; not streaming to it%s",
                problem, off,
            )  # fmt: skip
    if not config.enabled:
        return None
    from ik_service.trace.tracer import Tracer

    return Tracer(config, models).start()


__all__ = [
    "DEFAULT_CONNECT_URL",
    "TICK_FIELDS",
    "RowBuffer",
    "SessionColumns",
    "TraceConfig",
    "add_trace_arguments",
    "columns_from_ticks",
    "config_from_args",
    "tracer_from_args",
]

"""Tracing options: where the Rerun trace goes, and the command-line flags that set them.

This module does not import rerun, so a parser can be built (and ``--help`` printed) without
loading the SDK.
"""

from __future__ import annotations

import argparse
import math
import os
import re
from dataclasses import dataclass
from pathlib import Path

from ik_service.errors import InvalidOptions

DEFAULT_CONNECT_URL = "rerun+http://127.0.0.1:9876/proxy"
"""Where ``--rerun-connect`` sends the trace when no URL is given (the native viewer's default)."""

FILE_FLUSH_S = 0.5
"""The logger thread's period when traces only go to files [s]."""

_URL = re.compile(r"^rerun(\+https?)?://[^/\s]+/proxy$")


@dataclass(frozen=True)
class TraceConfig:
    """Where and how to record traces.

    Tracing is on when at least one sink is set (:attr:`enabled`).

    Attributes:
        save_dir: write ``.rrd`` files into this folder (created if missing).
        per_session: with ``save_dir``, one file per streaming session
            (``session-<sid>.rrd``) besides the run file that holds the solves; otherwise one
            file per service run holds everything.
        connect_url: stream to a running viewer (``rerun+http://host:port/proxy``).
        serve: host a gRPC server and the web viewer on 127.0.0.1 (sessions in per-session mode
            are not served: they go to their files).
        serve_grpc_port: port of the hosted gRPC server.
        serve_web_port: port of the hosted web viewer (HTTP).
        flush_interval_s: period of the logger thread [s], in [0.005, 5]; 0.05 to 0.1 keeps a
            connected viewer live while each flush sends tens of ticks at once.
        robot_rate_hz: rate of the 3D updates (robot joints, target and tip axes) [Hz]; the
            plots get every tick. A viewer draws at most 60 frames per second, and the joint
            transforms are most of the logging cost, so 500 Hz ticks are shown at 50 Hz.
        buffer_rows: tick records buffered between two flushes (all sessions together);
            further records are dropped (and counted) rather than blocking the control loop.
        run_name: base name of the run file (default ``ik-service-<utc time>-<pid>``).
        application_id: Rerun application id (viewers keep one blueprint per application).

    """

    save_dir: Path | None = None
    per_session: bool = False
    connect_url: str | None = None
    serve: bool = False
    serve_grpc_port: int = 9876
    serve_web_port: int = 9090
    flush_interval_s: float = 0.08
    robot_rate_hz: float = 50.0
    buffer_rows: int = 4096
    run_name: str | None = None
    application_id: str = "ik-service"

    def __post_init__(self) -> None:
        if not (math.isfinite(self.flush_interval_s) and 0.005 <= self.flush_interval_s <= 5.0):
            raise InvalidOptions(
                f"flush_interval_s must be in [0.005, 5] s, got {self.flush_interval_s!r}"
            )
        if not (math.isfinite(self.robot_rate_hz) and 1.0 <= self.robot_rate_hz <= 1000.0):
            raise InvalidOptions(
                f"robot_rate_hz must be in [1, 1000] Hz, got {self.robot_rate_hz!r}"
            )
        if not (isinstance(self.buffer_rows, int) and 16 <= self.buffer_rows <= 10_000_000):
            raise InvalidOptions(f"buffer_rows must be in [16, 10000000], got {self.buffer_rows!r}")
        for name in ("serve_grpc_port", "serve_web_port"):
            port = getattr(self, name)
            if not (isinstance(port, int) and 0 < port < 65536):
                raise InvalidOptions(f"{name} must be a port in [1, 65535], got {port!r}")
        if self.serve and self.serve_grpc_port == self.serve_web_port:
            raise InvalidOptions("serve_grpc_port and serve_web_port must differ")
        if self.connect_url is not None and not _URL.match(self.connect_url):
            raise InvalidOptions(
                f"connect_url must look like {DEFAULT_CONNECT_URL} (scheme rerun://, rerun+http:// "
                f"or rerun+https://, path /proxy), got {self.connect_url!r}"
            )
        if self.per_session and self.save_dir is None:
            raise InvalidOptions(
                "per_session needs save_dir (--rerun-per-session needs --rerun-save DIR)"
            )

    @property
    def logger_period_s(self) -> float:
        """The logger thread's period [s].

        ``flush_interval_s``, or at least :data:`FILE_FLUSH_S` when only files are written (no
        viewer to keep live): each flush sends one chunk per entity, so fewer flushes write
        fewer, larger chunks.
        """
        if self.connect_url is None and not self.serve:
            return max(self.flush_interval_s, FILE_FLUSH_S)
        return self.flush_interval_s

    @property
    def enabled(self) -> bool:
        """True when at least one sink is configured."""
        return self.save_dir is not None or self.connect_url is not None or self.serve

    def resolved_run_name(self) -> str:
        """Return the run file's base name (without ``.rrd``)."""
        if self.run_name:
            return self.run_name
        import time

        stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
        return f"ik-service-{stamp}-{os.getpid()}"


def add_trace_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the ``--rerun-*`` flags to a parser (an argument group named "tracing (Rerun)")."""
    group = parser.add_argument_group(
        "tracing (Rerun)", "off unless one of --rerun-save, --rerun-connect, --rerun-serve is given"
    )
    group.add_argument(
        "--rerun-save",
        metavar="DIR",
        type=Path,
        default=None,
        help="write an .rrd trace per service run into DIR (open it with `rerun FILE`)",
    )
    group.add_argument(
        "--rerun-per-session",
        action="store_true",
        help="with --rerun-save: one .rrd per streaming session (session-<sid>.rrd)",
    )
    group.add_argument(
        "--rerun-connect",
        metavar="URL",
        nargs="?",
        const=DEFAULT_CONNECT_URL,
        default=None,
        help=f"stream the trace to a running viewer (default URL {DEFAULT_CONNECT_URL})",
    )
    group.add_argument(
        "--rerun-serve",
        action="store_true",
        help="host a gRPC server and the web viewer on 127.0.0.1 (ports: --rerun-grpc-port, "
        "--rerun-web-port)",
    )
    group.add_argument("--rerun-grpc-port", metavar="PORT", type=int, default=9876)
    group.add_argument("--rerun-web-port", metavar="PORT", type=int, default=9090)


def config_from_args(args: argparse.Namespace) -> TraceConfig:
    """Build a :class:`TraceConfig` from parsed ``--rerun-*`` flags.

    Raises:
        InvalidOptions: if the flags are inconsistent (the message names the flag).

    """
    return TraceConfig(
        save_dir=getattr(args, "rerun_save", None),
        per_session=bool(getattr(args, "rerun_per_session", False)),
        connect_url=getattr(args, "rerun_connect", None),
        serve=bool(getattr(args, "rerun_serve", False)),
        serve_grpc_port=int(getattr(args, "rerun_grpc_port", 9876)),
        serve_web_port=int(getattr(args, "rerun_web_port", 9090)),
    )

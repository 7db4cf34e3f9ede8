"""``ik-service``: the command line of the zenoh IK service.

With no arguments: zenoh peer listening on ``tcp/127.0.0.1:7447``, multicast scouting off, every
preset loaded, one worker process per core. In client mode (``--mode client --connect ROUTER``) no
listen endpoint is bound unless ``--listen`` gives one, so any number of instances run on one
machine behind a router; a peer whose listen port is taken stops with a message saying so. Logs
are JSON lines on stderr. SIGINT and SIGTERM stop it cleanly.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import os
import re
import signal
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from ik_contract.zconfig import (
    DEFAULT_ENDPOINT,
    add_zenoh_arguments,
    connect_problem,
    options_from_args,
)

from ik_service.errors import IKError
from ik_service.wire import oplog
from ik_service.wire.config import ServiceConfig, load_toml
from ik_service.wire.logs import setup_logging
from ik_service.wire.model_files import add_model_arguments, model_file_from_args


def version_line() -> str:
    """What ``ik-service --version`` prints: the release and the wire protocol version."""
    import ik_contract

    from ik_service import __version__

    return f"ik-service {__version__} (wire protocol v{ik_contract.VERSION})"


def parser() -> argparse.ArgumentParser:
    """The ``ik-service`` argument parser."""
    p = argparse.ArgumentParser(
        prog="ik-service",
        description="Inverse-kinematics service over zenoh (wire contract v1: schemas/README.md).",
    )
    p.add_argument("--version", action="version", version=version_line())
    p.add_argument("--service-config", metavar="FILE", help="service configuration (TOML)")
    p.add_argument(
        "--models",
        metavar="ID[,ID...]",
        help="preset models to load, comma separated (default: every preset)",
    )
    p.add_argument("--workers", type=int, help="solver worker processes (default: one per core)")
    p.add_argument(
        "--no-fast-path",
        dest="fast_path",
        action="store_false",
        default=None,
        help="send every solve to the workers (default: single targets get a bounded in-process "
        "first pass, the seed and the seed-database neighbours, before the workers)",
    )
    data = p.add_mutually_exclusive_group()
    data.add_argument(
        "--data-dir",
        metavar="DIR",
        help="where registered models are stored and loaded from at start (default: "
        "$XDG_STATE_HOME/ik-service, else ~/.local/state/ik-service)",
    )
    data.add_argument(
        "--no-data-dir",
        action="store_true",
        help="keep registered models in memory only: they are lost when the service stops",
    )
    p.add_argument(
        "--queue-size", type=int, help="requests waiting for a worker before BUSY (a batch is one)"
    )
    p.add_argument("--max-batch", type=int, help="most targets in one solve request")
    p.add_argument("--max-models", type=int, help="most models held (presets + registered)")
    p.add_argument("--max-urdf-bytes", type=int, help="largest URDF text accepted [bytes]")
    p.add_argument("--max-timeout-ms", type=float, help="largest timeout_ms of a solve [ms]")
    p.add_argument("--max-iterations", type=int, help="largest max_iterations of a solve")
    p.add_argument("--max-restarts", type=int, help="largest max_restarts of a solve")
    p.add_argument(
        "--max-work-ms",
        type=float,
        help="most solver time one request may ask for, targets x timeout_ms [ms] (default 60000)",
    )
    p.add_argument(
        "--max-queued-targets", type=int, help="most targets waiting for a worker before BUSY"
    )
    p.add_argument(
        "--deadline-margin-ms",
        type=float,
        help="a request's default deadline: targets x timeout_ms plus this [ms] (default 1000)",
    )
    p.add_argument(
        "--max-deadline-ms", type=float, help="a request's deadline_ms is cut to this [ms]"
    )
    p.add_argument(
        "--chunk-ms",
        type=float,
        help="time slice of a batch chunk on a worker [ms] (default 20); longer targets make "
        "long jobs, of which one client holds at most workers - 1 workers",
    )
    p.add_argument(
        "--watchdog-margin-ms",
        type=float,
        help="a worker that has not answered within its job's budget plus this [ms] is "
        "replaced (default 2000)",
    )
    g = p.add_argument_group("sessions ([sessions] table)")
    g.add_argument("--max-sessions", type=int, help="most streaming sessions open at once")
    g.add_argument("--session-threads", type=int, help="tick threads the sessions share")
    g.add_argument(
        "--realtime",
        type=int,
        metavar="PRIO",
        help="SCHED_FIFO priority of the tick threads, 1-99 (0: the normal policy)",
    )
    g.add_argument(
        "--switch-interval", type=float, metavar="S", help="the process's GIL switch interval [s]"
    )
    p.add_argument(
        "--ros2",
        action="store_true",
        help="also serve ROS 2 over rmw_zenoh: MoveIt's compute_ik / compute_fk, controller "
        "streams ([ros2] table; needs the 'ros2' extra). Next to rmw_zenohd (port 7447) use "
        "--connect tcp/127.0.0.1:7447 --listen tcp/127.0.0.1:<free port>",
    )
    p.add_argument("--log-level", choices=("debug", "info", "warning", "error"))
    add_model_arguments(p)
    try:
        from ik_service.trace import add_trace_arguments
    except ImportError:  # tracing is optional
        pass
    else:
        add_trace_arguments(p)
    add_zenoh_arguments(p)
    return p


def build(args: argparse.Namespace) -> tuple[ServiceConfig, Any]:
    """Service config and zenoh Config from parsed flags (TOML file first, flags on top)."""
    cfg = load_toml(args.service_config) if args.service_config else ServiceConfig()
    if args.models:
        cfg.models = [m.strip() for m in args.models.split(",") if m.strip()]
    if args.workers is not None:
        cfg.workers = args.workers
    if args.log_level:
        cfg.log_level = args.log_level
    if args.fast_path is not None:
        cfg.fast_path = args.fast_path
    if args.data_dir:
        cfg.data_dir = str(Path(args.data_dir).expanduser())
    elif args.no_data_dir:
        cfg.data_dir = None
    for name in (
        "queue_size",
        "max_batch",
        "max_models",
        "max_urdf_bytes",
        "max_timeout_ms",
        "max_iterations",
        "max_restarts",
        "max_work_ms",
        "max_queued_targets",
        "deadline_margin_ms",
        "max_deadline_ms",
        "chunk_ms",
        "watchdog_margin_ms",
    ):
        value = getattr(args, name)
        if value is not None:
            setattr(cfg.limits, name, value)
    for flag, name in (
        ("max_sessions", "max_sessions"),
        ("session_threads", "threads"),
        ("realtime", "realtime_priority"),
        ("switch_interval", "switch_interval"),
    ):
        value = getattr(args, flag)
        if value is not None:
            setattr(cfg.sessions, name, value)
    model = model_file_from_args(args)
    if model is not None:
        cfg.model_files = [m for m in cfg.model_files if m.id != model.id] + [model]
    if args.measured_tolerance is not None:
        cfg.limits.measured_tolerance = args.measured_tolerance
    cfg.validate()
    client = (args.mode or cfg.zenoh.get("mode")) == "client"
    zopts = options_from_args(
        args, default_mode="peer", default_listen=[] if client else [DEFAULT_ENDPOINT],
        base=cfg.zenoh,
    )  # fmt: skip
    return cfg, zopts.to_config()


def attach_tracer(args: argparse.Namespace, service: Any) -> Any:
    """Connect the ``--rerun-*`` tracer (``ik_service.trace``) to the service, if asked."""
    if not any(getattr(args, a, None) for a in ("rerun_save", "rerun_connect", "rerun_serve")):
        return None
    from ik_service.trace import tracer_from_args
    from ik_service.wire.service import Hooks

    tracer = tracer_from_args(args, service.registry.get)
    if tracer is None:
        return None
    tracer.scene_of = lambda model: service.scenes.get(model).to_wire()
    service.attach(
        Hooks(
            solve=lambda ev: tracer.log_solve(ev.model, None, ev.to_result(), ev.target_pose()),
            row_factory=tracer.row_factory,
            on_session_closed=tracer.end_session,
        )
    )
    return tracer


TRACE_CLOSE_S = 1.0
"""At shutdown the trace sinks get this long [s] to take what is pending (a viewer that went
away is not waited for: SIGTERM stops the service within 2 s)."""


def ros2_config(args: argparse.Namespace, cfg: ServiceConfig) -> Any:
    """The ROS 2 adapter's checked settings when it is enabled, else None (nothing imported).

    Raises:
        InvalidOptions: a bad ``[ros2]`` table, or the ``ros2`` extra is not installed.
    """
    if not (getattr(args, "ros2", False) or (cfg.ros2 or {}).get("enabled") is True):
        return None
    try:
        import rosbags  # noqa: F401  (the adapter's codec)

        from ik_service.ros2.config import Ros2Config
    except ImportError as exc:
        from ik_service.errors import InvalidOptions

        raise InvalidOptions(
            f"--ros2 needs the 'ros2' extra: pip install 'ik-service[ros2]' ({exc})"
        ) from exc
    return Ros2Config.from_table(cfg.ros2)


def start_ros2(config: Any, service: Any) -> Any:
    """Start the ROS 2 adapter on the started service (None when not enabled)."""
    if config is None:
        return None
    from ik_service.ros2.adapter import Ros2Adapter

    adapter = Ros2Adapter(config, service)
    adapter.start()
    return adapter


def start_error(exc: Exception, zconf: Any) -> str:
    """Why the start failed (a zenoh session that could not connect is explained as by ``ik``).

    That is: an unreadable TLS file, a router that refused the certificate, or nothing listening.
    """
    if "Unable to connect" in str(exc):
        return connect_problem(zconf, exc)
    if "in use" in str(exc).lower():
        detail = re.sub(r"\s+at \S+\.rs:\d+\.?\]?", "", str(exc)).rstrip(".]")
        return (
            f"a listen endpoint is taken (another ik-service on this machine?): {detail}. Give "
            "this instance its own --listen (tcp/127.0.0.1:0 picks a free port), or run the "
            "instances as --mode client --connect ROUTER behind a router (no listen endpoint)"
        )
    return str(exc)


def main(argv: Sequence[str] | None = None) -> int:
    """Run the service until SIGINT or SIGTERM."""
    args = parser().parse_args(argv)
    try:
        cfg, zconf = build(args)
        ros2 = ros2_config(args, cfg)
    except (IKError, ValueError) as exc:
        print(f"ik-service: {getattr(exc, 'message', exc)}", file=sys.stderr)
        return 2
    setup_logging(cfg.log_level)
    log = logging.getLogger("ik_service")
    from ik_service.wire import forkserver  # loads the workers' models while the service imports

    level = logging.getLogger().getEffectiveLevel()
    forkserver.start(cfg.models, dataclasses.asdict(cfg.limits), level)
    from ik_service.wire.service import IKService

    stop = threading.Event()

    def on_signal(signum: int, _frame: Any) -> None:
        log.info("signal received; stopping", extra={"signal": signal.Signals(signum).name})
        stop.set()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    t0 = time.monotonic()
    oplog.log_endpoints(zconf)
    oplog.compile_kernels_if_cold()
    try:
        service = IKService(cfg, zconf)
    except IKError as exc:
        log.error("cannot start: %s", exc.message)
        return 2
    tracer = adapter = None
    try:
        tracer = attach_tracer(args, service)
        service.start()
        adapter = start_ros2(ros2, service)
    except Exception as exc:
        log.error("cannot start: %s", start_error(exc, zconf))
        if adapter is not None:
            adapter.close()
        service.close()
        if tracer is not None:
            tracer.close(timeout_s=TRACE_CLOSE_S)
        return 1
    log.info("ready", extra={"startup_s": round(time.monotonic() - t0, 3)})
    try:
        while not stop.wait(0.5):
            pass
    finally:
        if adapter is not None:
            adapter.close()
        service.close()
        if tracer is not None:
            tracer.close(timeout_s=TRACE_CLOSE_S)
    return 0


def run() -> None:
    """The ``ik-service`` entry point: :func:`main`, then exit without finalizing the interpreter.

    By then :func:`main` has closed everything the service holds (sessions, zenoh session,
    workers, store, traces). Threads of zenoh's native runtime can outlive that and call into
    Python (dropping a callback); finalizing the interpreter under them aborts the process
    (SIGABRT, "FATAL: exception not rethrown") instead of exiting with main's code. So the logs
    and standard streams are flushed and the process exits directly.
    """
    code = main()
    logging.shutdown()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


if __name__ == "__main__":
    run()

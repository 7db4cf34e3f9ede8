"""``ik``: command line of the IK service.

::

    ik models
    ik describe panda
    ik fk panda --q 0 -0.3 0 -2 0 1.8 0.8
    ik solve panda --pos 0.4 0.1 0.5 --quat 1 0 0 0     (quaternion x y z w)
    ik solve panda --pos 0.4 0.1 0.5 --rpy 3.14159 0 0  (roll pitch yaw [rad], the same target)
    ik bench panda --n 1000
    ik register arm.urdf --tip tool0 [--id my_arm] [--lock J ...] [--replace]
    ik unregister my_arm
    ik stream panda [--rate 500 --duration 10]   (a figure-eight session, prints the error)
    ik trace panda SESSION --save refs.rrd       (Rerun; the ik-client[trace] extra)

Readable tables by default, ``--json`` for scripts (JSON on stdout for every command, errors
included). The zenoh flags go before or after the subcommand. Exit codes:
:mod:`ik_client.cliutil` (0 success, 1 not solved, 2 usage or bad request, 3 no service or
transport, 4 access denied, 130 interrupted).

Each subcommand is added by a function taking the subparsers object (``solve_cli``,
``bench_cli``, ``figure_eight``, ``trace_cli``; the small ones are here) and runs as
``args.func(ik, args)`` with an open :class:`~ik_client.client.IKClient`
(``args.func_no_client(args)`` for a command that opens its own zenoh session, like ``trace``).
"""

from __future__ import annotations

import argparse
import math
import os
import sys
from collections.abc import Callable, Sequence
from typing import Any

from ik_contract.zconfig import DEFAULT_ENDPOINT, add_zenoh_arguments, options_from_args

from ik_client import __version__, bench_cli, cliutil, solve_cli
from ik_client.batch_cli import add_batch_parser, cmd_batch
from ik_client.client import IKClient
from ik_client.cliutil import Parser, UsageError, common, print_json, table
from ik_client.errors import IKClientError
from ik_client.figure_eight import add_stream_parser, cmd_stream
from ik_client.register_cli import add_register_parser
from ik_client.types import rpy_from_quat


def _num(x: float | None, fmt: str = ".4f") -> str:
    return "-" if x is None or not math.isfinite(x) else format(x, fmt)


def cmd_models(ik: IKClient, args: argparse.Namespace) -> int:
    """``ik models``."""
    models = ik.models(timeout=args.timeout)
    if args.json:
        print_json([m.to_json() for m in models])
        return 0
    rows = [
        [m.model, str(m.dof), m.default_tip, ", ".join(m.tips[1:]), m.description] for m in models
    ]
    print(table(rows, ["model", "dof", "default tip", "other tips", "description"]))
    return 0


def cmd_describe(ik: IKClient, args: argparse.Namespace) -> int:
    """``ik describe MODEL``."""
    m = ik.describe(args.model, timeout=args.timeout)
    if args.json:
        print_json(m.to_json())
        return 0
    print(f"{m.model}: {m.description} ({m.source})")
    print(f"tips: {', '.join(m.tips)} (default {m.default_tip})")
    rows = [
        [j.name, j.type, _num(j.lower), _num(j.upper), _num(j.velocity, ".3f")] for j in m.joints
    ]
    print(table(rows, ["joint", "type", "lower", "upper", "velocity"]))
    print(f"frames: {len(m.frames)} (see --json)")
    if m.service_version:
        print(f"served by {m.service} (ik-service {m.service_version})")
    return 0


def cmd_fk(ik: IKClient, args: argparse.Namespace) -> int:
    """``ik fk MODEL --q ...``."""
    r = ik.fk(args.model, list(args.q), tip=args.tip, timeout=args.timeout)
    p, q = r.pose.position, r.pose.orientation
    if args.json:
        print_json(
            {
                "tip": r.tip,
                "pose": {"position": p, "orientation": q},
                "rpy": list(rpy_from_quat(q)),
            }
        )
        return 0
    print(f"tip {r.tip}")
    print(f"position [m]        {p[0]: .6f} {p[1]: .6f} {p[2]: .6f}")
    print(f"orientation x y z w {q[0]: .6f} {q[1]: .6f} {q[2]: .6f} {q[3]: .6f}")
    print("rpy [rad]           {: .6f} {: .6f} {: .6f}".format(*rpy_from_quat(q)))
    return 0


def cmd_unregister(ik: IKClient, args: argparse.Namespace) -> int:
    """``ik unregister MODEL``."""
    r = ik.unregister(args.model, timeout=args.timeout)
    if args.json:
        print_json({"model": r.model, "sessions_closed": r.sessions_closed}, indent=None)
    else:
        print(f"unregistered {r.model} ({r.sessions_closed} open sessions closed)")
    return 0


def add_trace_parser(sub: Any) -> None:
    """``ik trace`` (from :mod:`ik_client.trace_cli`, which needs the ``trace`` extra)."""
    try:
        from ik_client import trace_cli
    except ImportError as exc:  # numpy or rerun-sdk missing: the light install
        missing = exc.name or "rerun-sdk"
        s = sub.add_parser(
            "trace",
            help="log a session's references to Rerun (needs: pip install 'ik-client[trace]')",
        )
        s.add_argument("rest", nargs=argparse.REMAINDER, help=argparse.SUPPRESS)

        def unavailable(_args: argparse.Namespace) -> int:
            raise UsageError(
                f"ik trace needs {missing} (not installed): pip install 'ik-client[trace]'"
            )

        s.set_defaults(func_no_client=unavailable)
        return
    s = trace_cli.add_trace_parser(sub, zenoh_options=False)
    bounded = {"duration": cliutil.positive_float, "max_refs": cliutil.positive_int}
    for action in s._actions:  # the trace module's own flags, validated like every other
        action.type = bounded.get(action.dest, action.type)
    add_zenoh_arguments(s, repeat=True)
    s.set_defaults(func_no_client=trace_cli.run_trace)


def parser() -> argparse.ArgumentParser:
    """The ``ik`` argument parser."""
    p = Parser(
        prog="ik",
        description="Client of the zenoh IK service.\n"
        "Quaternions are in the order x y z w everywhere (the identity is 0 0 0 1).",
        epilog=cliutil.EXIT_CODES_HELP,
    )
    p.add_argument(
        "--version", action="version", version=f"ik {__version__} (ik-client, wire protocol v1)"
    )
    p.add_argument("--timeout", type=cliutil.positive_float, default=5.0, help="query timeout [s]")
    add_zenoh_arguments(p, mode_default="peer", connect_default=[DEFAULT_ENDPOINT])
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND", parser_class=Parser)

    s = sub.add_parser("models", help="list the models served")
    common(s)
    s.set_defaults(func=cmd_models)
    s = sub.add_parser("describe", help="joints, limits and tips of a model")
    s.add_argument("model", help="model id")
    common(s)
    s.set_defaults(func=cmd_describe)
    s = sub.add_parser(
        "fk",
        help="forward kinematics (pose with quaternion x y z w)",
        description="Forward kinematics: the tip's world pose. The orientation is printed as a "
        "quaternion\nin the order x y z w (the identity is 0 0 0 1) and as roll pitch yaw [rad].",
    )
    s.add_argument("model", help="model id")
    s.add_argument(
        "--q", type=cliutil.finite_float, nargs="+", required=True, metavar="V",
        help="joint values in model order [rad] or [m]",
    )  # fmt: skip
    s.add_argument("--tip", help="tip frame (default: the model's default tip)")
    common(s)
    s.set_defaults(func=cmd_fk)
    solve_cli.add_solve_parser(sub)
    common(bench_cli.add_bench_parser(sub))
    common(add_register_parser(sub))
    s = sub.add_parser("unregister", help="remove a registered model (every instance)")
    s.add_argument("model", help="model id")
    common(s)
    s.set_defaults(func=cmd_unregister)
    s = add_stream_parser(sub)
    add_zenoh_arguments(s, repeat=True)
    s.set_defaults(func=cmd_stream)
    add_trace_parser(sub)
    s = add_batch_parser(sub)
    add_zenoh_arguments(s, repeat=True)
    s.set_defaults(func=cmd_batch)
    return p


COMMANDS: dict[str, Callable[[IKClient, argparse.Namespace], int]] = {}
"""Subcommands whose parser sets no ``func`` default: name -> ``command(ik, args)``."""


def _run(args: argparse.Namespace) -> int:
    check = getattr(args, "check", None)  # a subcommand's checks across its flags
    if check is not None:
        check(args)
    if getattr(args, "func_no_client", None) is not None:
        return int(args.func_no_client(args))
    func = getattr(args, "func", None) or COMMANDS[args.command]
    try:
        zopts = options_from_args(args, default_mode="peer", default_connect=[DEFAULT_ENDPOINT])
    except ValueError as exc:
        raise UsageError(str(exc)) from exc
    with IKClient(options=zopts, timeout=args.timeout) as ik:
        return int(func(ik, args))


def main(argv: Sequence[str] | None = None) -> int:
    """Run one ``ik`` command; returns the exit code (see :mod:`ik_client.cliutil`)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    as_json = "--json" in argv
    Parser.json_errors = as_json
    try:
        args = parser().parse_args(argv)
        return _run(args)
    except BrokenPipeError:  # e.g. `ik solve ... | head -1`: the reader left, not an error
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return cliutil.OK
    except KeyboardInterrupt:  # Ctrl-C: quietly
        return cliutil.INTERRUPTED
    except (IKClientError, ValueError) as exc:  # UsageError and ConfigError are ValueErrors
        if as_json:
            print_json(cliutil.error_json(exc))
        print(f"ik: {exc}", file=sys.stderr)
        return cliutil.exit_code(exc)


if __name__ == "__main__":
    sys.exit(main())


__all__ = ["COMMANDS", "common", "main", "parser"]

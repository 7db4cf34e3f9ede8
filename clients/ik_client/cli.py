"""``ik``: command line of the IK service.

::

    ik models
    ik describe panda
    ik fk panda --q 0 0 0 -1.5 0 1.5 0
    ik solve panda --pos 0.4 0.1 0.5 --quat 1 0 0 0 [--seed ...] [--json]
    ik bench panda --n 1000
    ik register my_arm arm.urdf --tip tool0 [--lock J ...] [--replace]
    ik unregister my_arm
    ik stream panda [--rate 500 --duration 10]   (a figure-eight session, prints the error)
    ik trace ...            (Rerun trace viewer helper, see ``ik trace --help``)

Readable tables by default, ``--json`` for scripts. Exit status: 0 success, 1 no solution or a
service error, 2 bad usage, 3 no service / timeout / cannot connect, 4 access denied (a query the
router's access control list most likely refused; see SECURITY.md).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from ik_contract.zconfig import DEFAULT_ENDPOINT, add_zenoh_arguments, options_from_args

from ik_client.batch_cli import add_batch_parser, cmd_batch
from ik_client.client import IKClient
from ik_client.errors import AccessDeniedError, IKClientError, ServiceError, TransportError
from ik_client.figure_eight import add_stream_parser, cmd_stream
from ik_client.types import ModelInfo, SolveResult


def _table(rows: list[list[str]], header: list[str]) -> str:
    widths = [max(len(str(r[i])) for r in [header, *rows]) for i in range(len(header))]
    line = "  ".join(h.ljust(w) for h, w in zip(header, widths, strict=True))
    out = [line, "  ".join("-" * w for w in widths)]
    out += ["  ".join(str(c).ljust(w) for c, w in zip(r, widths, strict=True)) for r in rows]
    return "\n".join(out)


def _num(x: float | None, fmt: str = ".4f") -> str:
    return "-" if x is None or not math.isfinite(x) else format(x, fmt)


def _info_json(m: ModelInfo) -> dict[str, Any]:
    return {
        "model": m.model,
        "description": m.description,
        "joints": [
            {
                "name": j.name,
                "type": j.type,
                "lower": j.lower if math.isfinite(j.lower) else None,
                "upper": j.upper if math.isfinite(j.upper) else None,
                "velocity": j.velocity,
            }
            for j in m.joints
        ],
        "tips": list(m.tips),
        "default_tip": m.default_tip,
        "frames": list(m.frames),
    }


def _result_json(r: SolveResult) -> dict[str, Any]:
    return {
        "error_code": r.code,
        "error_name": r.name,
        "message": r.message,
        "status": r.status,
        "solution": {"name": list(r.joint_names), "position": list(r.positions)},
        "residual": {"position": r.position_residual, "rotation": r.rotation_residual},
        "iterations": r.iterations,
        "restarts": r.restarts,
        "solve_us": r.solve_us,
        "tip": r.tip,
    }


def cmd_models(ik: IKClient, args: argparse.Namespace) -> int:
    """``ik models``."""
    models = ik.models(timeout=args.timeout)
    if args.json:
        print(json.dumps([_info_json(m) for m in models], indent=2))
        return 0
    rows = [
        [m.model, str(m.dof), m.default_tip, ", ".join(m.tips[1:]), m.description] for m in models
    ]
    print(_table(rows, ["model", "dof", "default tip", "other tips", "description"]))
    return 0


def cmd_describe(ik: IKClient, args: argparse.Namespace) -> int:
    """``ik describe MODEL``."""
    m = ik.describe(args.model, timeout=args.timeout)
    if args.json:
        print(json.dumps(_info_json(m), indent=2))
        return 0
    print(f"{m.model}: {m.description} ({m.source})")
    print(f"tips: {', '.join(m.tips)} (default {m.default_tip})")
    rows = [
        [j.name, j.type, _num(j.lower), _num(j.upper), _num(j.velocity, ".3f")] for j in m.joints
    ]
    print(_table(rows, ["joint", "type", "lower", "upper", "velocity"]))
    print(f"frames: {len(m.frames)} (see --json)")
    return 0


def cmd_fk(ik: IKClient, args: argparse.Namespace) -> int:
    """``ik fk MODEL --q ...``."""
    r = ik.fk(args.model, list(args.q), tip=args.tip, timeout=args.timeout)
    if args.json:
        print(
            json.dumps(
                {
                    "tip": r.tip,
                    "pose": {"position": r.pose.position, "orientation": r.pose.orientation},
                }
            )
        )
        return 0
    p, q = r.pose.position, r.pose.orientation
    print(f"tip {r.tip}")
    print(f"position     [m]  {p[0]: .6f} {p[1]: .6f} {p[2]: .6f}")
    print(f"orientation xyzw  {q[0]: .6f} {q[1]: .6f} {q[2]: .6f} {q[3]: .6f}")
    return 0


def _solve_kwargs(args: argparse.Namespace) -> dict[str, Any]:
    kw: dict[str, Any] = {
        "tip": args.tip,
        "timeout_ms": args.timeout_ms,
        "mode": args.solve_mode,
        "rng_seed": args.rng_seed,
    }
    if args.tol is not None:
        kw["tolerance"] = tuple(args.tol)
    if args.seed is not None:
        kw["seed"] = list(args.seed)
    return kw


def cmd_solve(ik: IKClient, args: argparse.Namespace) -> int:
    """``ik solve MODEL --pos X Y Z --quat X Y Z W``."""
    r = ik.solve(args.model, args.pos, args.quat, **_solve_kwargs(args))
    if args.json:
        print(json.dumps(_result_json(r), indent=2))
        return 0 if r.success else 1
    print(f"{r.name} ({r.code}){': ' + r.message if r.message else ''}")
    rows = [[n, f"{v: .6f}"] for n, v in zip(r.joint_names, r.positions, strict=True)]
    print(_table(rows, ["joint", "position"]))
    print(
        f"residual: position {r.position_residual:.3g} m, rotation {r.rotation_residual:.3g} rad; "
        f"{r.iterations} iterations, {r.restarts} restarts, {r.solve_us:.0f} us solve"
    )
    return 0 if r.success else 1


def _progress(i: int, n: int, width: int = 30) -> None:
    done = int(width * i / n)
    sys.stderr.write(f"\r[{'#' * done}{'.' * (width - done)}] {i}/{n}")
    sys.stderr.flush()


def cmd_bench(ik: IKClient, args: argparse.Namespace) -> int:
    """``ik bench MODEL --n N``: end-to-end latency of single solves to random reachable targets."""
    import random

    info = ik.describe(args.model, timeout=args.timeout)
    rng = random.Random(args.rng_seed if args.rng_seed is not None else 0)
    targets = []
    for _ in range(args.n):
        q = [
            rng.uniform(
                j.lower if math.isfinite(j.lower) else -math.pi,
                j.upper if math.isfinite(j.upper) else math.pi,
            )
            for j in info.joints
        ]
        targets.append(ik.fk(args.model, q, tip=args.tip).pose)
    lat: list[float] = []
    solve_us: list[float] = []
    ok = 0
    for i, pose in enumerate(targets):
        t0 = time.perf_counter()
        r = ik.solve(args.model, pose, tip=args.tip, timeout_ms=args.timeout_ms)
        lat.append((time.perf_counter() - t0) * 1e3)
        solve_us.append(r.solve_us)
        ok += r.success
        if not args.json and (i % max(1, args.n // 50) == 0 or i == args.n - 1):
            _progress(i + 1, args.n)
    if not args.json:
        sys.stderr.write("\n")
    lat.sort()
    solve_us.sort()

    def pct(values: list[float], p: float) -> float:
        return values[min(len(values) - 1, int(p / 100 * len(values)))]

    out = {
        "model": args.model,
        "n": args.n,
        "success_rate": ok / args.n,
        "latency_ms": {
            "p50": pct(lat, 50),
            "p95": pct(lat, 95),
            "p99": pct(lat, 99),
            "max": lat[-1],
        },
        "solve_ms": {
            "p50": pct(solve_us, 50) / 1e3,
            "p95": pct(solve_us, 95) / 1e3,
            "p99": pct(solve_us, 99) / 1e3,
        },
    }
    if args.json:
        print(json.dumps(out, indent=2))
        return 0
    rows = [
        ["end-to-end [ms]", *(f"{out['latency_ms'][k]:.3f}" for k in ("p50", "p95", "p99"))],
        ["solver [ms]", *(f"{out['solve_ms'][k]:.3f}" for k in ("p50", "p95", "p99"))],
    ]
    print(f"{args.model}: {args.n} solves, success {100 * out['success_rate']:.1f}%")
    print(_table(rows, ["", "p50", "p95", "p99"]))
    return 0


def cmd_register(ik: IKClient, args: argparse.Namespace) -> int:
    """``ik register MODEL URDF_FILE --tip TIP``."""
    try:
        urdf = Path(args.urdf).read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ValueError(f"cannot read {args.urdf}: {exc}") from exc
    m = ik.register(
        args.model,
        urdf,
        args.tip,
        args.lock,
        tips=args.tips,
        description=args.description,
        replace=args.replace,
    )
    if args.json:
        print(json.dumps(_info_json(m), indent=2))
    else:
        print(f"registered {m.model}: {m.dof} joints, tips {', '.join(m.tips)}")
    return 0


def cmd_unregister(ik: IKClient, args: argparse.Namespace) -> int:
    """``ik unregister MODEL``."""
    r = ik.unregister(args.model, timeout=args.timeout)
    if args.json:
        print(json.dumps({"model": r.model, "sessions_closed": r.sessions_closed}))
    else:
        print(f"unregistered {r.model} ({r.sessions_closed} open sessions closed)")
    return 0


def parser() -> argparse.ArgumentParser:
    """The ``ik`` argument parser."""
    p = argparse.ArgumentParser(prog="ik", description="Client of the zenoh IK service.")
    p.add_argument("--timeout", type=float, default=5.0, help="query timeout [s]")
    add_zenoh_arguments(p)
    sub = p.add_subparsers(dest="command", required=True)

    def common(sp: argparse.ArgumentParser) -> None:
        sp.add_argument("--json", action="store_true", help="print JSON instead of tables")
        add_zenoh_arguments(sp, repeat=True)

    s = sub.add_parser("models", help="list the models served")
    common(s)
    s = sub.add_parser("describe", help="joints, limits and tips of a model")
    s.add_argument("model")
    common(s)
    s = sub.add_parser("fk", help="forward kinematics")
    s.add_argument("model")
    s.add_argument("--q", type=float, nargs="+", required=True, help="joint values in model order")
    s.add_argument("--tip")
    common(s)
    for name in ("solve", "bench"):
        s = sub.add_parser(
            name, help="solve IK for one target" if name == "solve" else "latency benchmark"
        )
        s.add_argument("model")
        if name == "solve":
            s.add_argument("--pos", type=float, nargs=3, required=True, metavar=("X", "Y", "Z"))
            s.add_argument(
                "--quat", type=float, nargs=4, required=True, metavar=("X", "Y", "Z", "W")
            )
            s.add_argument("--seed", type=float, nargs="+", help="seed joint values in model order")
            s.add_argument("--tol", type=float, nargs=2, metavar=("POS", "ROT"), help="[m] [rad]")
            s.add_argument("--solve-mode", choices=("speed", "distance"), dest="solve_mode")
        else:
            s.add_argument("--n", type=int, default=200, help="number of solves")
        s.add_argument("--tip")
        s.add_argument("--timeout-ms", type=float, help="solver time budget [ms]")
        s.add_argument("--rng-seed", type=int)
        common(s)
    s = sub.add_parser("register", help="register a model from a URDF file (every instance)")
    s.add_argument("model", help="the new model's id ([a-z0-9_-]{1,64})")
    s.add_argument("urdf", help="URDF file (meshes are never read)")
    s.add_argument("--tip", required=True, help="default tip frame")
    s.add_argument("--lock", nargs="+", default=[], metavar="JOINT", help="joints locked")
    s.add_argument("--tips", nargs="+", default=[], metavar="FRAME", help="further tip frames")
    s.add_argument("--description", default="", help="one line for listings")
    s.add_argument(
        "--replace", action="store_true", help="replace the model registered under this id"
    )
    common(s)
    s = sub.add_parser("unregister", help="remove a registered model (every instance)")
    s.add_argument("model")
    common(s)
    s = add_stream_parser(sub)
    add_zenoh_arguments(s, repeat=True)
    add_zenoh_arguments(add_batch_parser(sub), repeat=True)
    return p


COMMANDS = {
    "models": cmd_models,
    "describe": cmd_describe,
    "fk": cmd_fk,
    "solve": cmd_solve,
    "bench": cmd_bench,
    "register": cmd_register,
    "unregister": cmd_unregister,
    "stream": cmd_stream,
    "batch": cmd_batch,
}


def main(argv: Sequence[str] | None = None) -> int:
    """Run one ``ik`` command (``ik trace ...`` is handed to :mod:`ik_client.trace_cli`)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["trace"]:
        from ik_client import trace_cli

        return int(trace_cli.main(argv[1:]))
    args = parser().parse_args(argv)
    try:
        zopts = options_from_args(args, default_mode="peer", default_connect=[DEFAULT_ENDPOINT])
        with IKClient(options=zopts, timeout=args.timeout) as ik:
            return COMMANDS[args.command](ik, args)
    except BrokenPipeError:  # e.g. `ik solve ... | head -1`: the reader left, not an error
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    except AccessDeniedError as exc:
        print(f"ik: {exc}", file=sys.stderr)
        return 4
    except TransportError as exc:
        print(f"ik: {exc}", file=sys.stderr)
        return 3
    except ServiceError as exc:
        print(f"ik: {exc}", file=sys.stderr)
        return 1
    except (IKClientError, ValueError) as exc:
        print(f"ik: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())

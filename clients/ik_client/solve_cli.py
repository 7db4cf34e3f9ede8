"""``ik solve MODEL --pos X Y Z --quat X Y Z W`` (or ``--rpy R P Y``): IK for one target.

The orientation is a unit quaternion in the order x y z w (``--quat``; ``--quat-order wxyz`` for
w first) or roll, pitch, yaw [rad] about the fixed x, y, z axes as in URDF (``--rpy``). The seed
is given in model order (``--seed``) or by joint name (``--seed-joint NAME=VALUE``: the joints not
named start at mid-range, the service's own default seed). Exit code 1 when not solved.
"""

from __future__ import annotations

import argparse
import math
from typing import Any

from ik_client import cliutil
from ik_client.client import IKClient
from ik_client.cliutil import QUAT_HELP, UsageError, common, print_json, table
from ik_client.tasks_cli import add_task_arguments, task_kwargs, task_result_json, tasks_of
from ik_client.types import SolveResult, quat_from_rpy, quat_xyzw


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
    } | task_result_json(r)


def _orientation(args: argparse.Namespace) -> tuple[float, float, float, float]:
    """The target quaternion (x, y, z, w) from ``--quat`` (in ``--quat-order``) or ``--rpy``."""
    if args.rpy is not None:
        return quat_from_rpy(*args.rpy)
    return quat_xyzw(args.quat, args.quat_order)


def _seed(ik: IKClient, args: argparse.Namespace) -> Any:
    """``--seed`` (model order) or ``--seed-joint NAME=VALUE ...`` (others at mid-range)."""
    if args.seed is not None:
        return list(args.seed)
    if not args.seed_joint:
        return None
    info = ik.describe(args.model, timeout=args.timeout)
    given = dict(args.seed_joint)
    unknown = sorted(set(given) - set(info.joint_names))
    if unknown:
        raise UsageError(
            f"--seed-joint: {args.model} has no joint {', '.join(unknown)}; "
            f"its joints are {', '.join(info.joint_names)}"
        )

    def mid(lower: float, upper: float) -> float:
        return 0.5 * (lower + upper) if math.isfinite(lower) and math.isfinite(upper) else 0.0

    return {j.name: given.get(j.name, mid(j.lower, j.upper)) for j in info.joints}


def _solve_kwargs(ik: IKClient, args: argparse.Namespace) -> dict[str, Any]:
    return {
        "tip": args.tip,
        "timeout_ms": args.timeout_ms,
        "mode": args.solve_mode,
        "rng_seed": args.rng_seed,
        "max_restarts": args.max_restarts,
        "max_iterations": args.max_iterations,
        "tolerance": None if args.tol is None else tuple(args.tol),
        "weights": None if args.weights is None else tuple(args.weights),
        "seed": _seed(ik, args),
    } | task_kwargs(args)


def _check(parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """Either ``--task`` (once per tip) or ``--pos`` with ``--quat``/``--rpy`` (usage error)."""
    if args.task:
        if args.pos is not None or args.quat is not None or args.rpy is not None or args.tip:
            parser.error("give either --task (once per tip) or --pos with --quat or --rpy")
        try:
            tasks_of(args.task)
        except UsageError as exc:
            parser.error(str(exc))
    elif args.pos is None or (args.quat is None and args.rpy is None):
        parser.error("the following arguments are required: --pos and --quat or --rpy (or --task)")


def cmd_solve(ik: IKClient, args: argparse.Namespace) -> int:
    """``ik solve MODEL --pos X Y Z --quat X Y Z W`` (or ``--rpy R P Y``), or ``--task`` per tip."""
    orientation: tuple[float, float, float, float] | None = None
    pos: list[float] = []
    if args.task:
        kw = _solve_kwargs(ik, args)
        kw.pop("tip")
        r = ik.solve_tasks(args.model, tasks_of(args.task), **kw)
    else:
        orientation, pos = _orientation(args), [float(v) for v in args.pos]
        r = ik.solve(args.model, pos, orientation, **_solve_kwargs(ik, args))
    code = cliutil.OK if r.success else cliutil.NOT_SOLVED
    if args.json:
        print_json(_result_json(r))
        return code
    print(f"{r.name} ({r.code}){': ' + r.message if r.message else ''}")
    if orientation is not None:
        q, x = orientation, pos
        print(
            f"target: position {x[0]:g} {x[1]:g} {x[2]:g} m, "
            f"orientation x y z w {q[0]:.4g} {q[1]:.4g} {q[2]:.4g} {q[3]:.4g}"
        )
    rows = [[n, f"{v: .6f}"] for n, v in zip(r.joint_names, r.positions, strict=True)]
    print(table(rows, ["joint", "position"]))
    print(
        f"residual: position {r.position_residual:.3g} m, rotation {r.rotation_residual:.3g} rad; "
        f"{r.iterations} iterations, {r.restarts} restarts, {r.solve_us:.0f} us solve"
    )
    for t in r.tasks:
        print(f"  tip {t.tip}: position {t.position:.3g} m, rotation {t.rotation:.3g} rad")
    return code


def add_solve_parser(sub: Any) -> argparse.ArgumentParser:
    """``ik solve``."""
    s = sub.add_parser(
        "solve",
        help="solve IK for one target",
        description="Solve IK for one target pose.\nThe orientation is a quaternion in the "
        "order x y z w (--quat; the identity is 0 0 0 1) or roll pitch yaw (--rpy).",
    )
    s.add_argument("model", help="model id (ik models lists them)")
    s.add_argument(
        "--pos", type=cliutil.finite_float, nargs=3, metavar=("X", "Y", "Z"),
        help="target position in the world frame [m] (required unless --task)",
    )  # fmt: skip
    rot = s.add_mutually_exclusive_group()
    rot.add_argument(
        "--quat", type=cliutil.finite_float, nargs=4, metavar=("X", "Y", "Z", "W"),
        help=f"target orientation: {QUAT_HELP}; e.g. 1 0 0 0 is a half turn about x",
    )  # fmt: skip
    rot.add_argument(
        "--rpy", type=cliutil.finite_float, nargs=3, metavar=("ROLL", "PITCH", "YAW"),
        help="target orientation as roll, pitch, yaw [rad] about the fixed x, y, z axes (URDF)",
    )  # fmt: skip
    s.add_argument(
        "--quat-order", choices=("xyzw", "wxyz"), default="xyzw",
        help="order of the four --quat values (wxyz as in Eigen's constructor, MuJoCo, "
        "roboticstoolbox)",
    )  # fmt: skip
    seed = s.add_mutually_exclusive_group()
    seed.add_argument(
        "--seed", type=cliutil.finite_float, nargs="+", metavar="V",
        help="seed joint values in model order [rad] or [m] (default: mid-range)",
    )  # fmt: skip
    seed.add_argument(
        "--seed-joint", type=cliutil.joint_value, nargs="+", action="extend", metavar="NAME=VALUE",
        help="seed joints by name; joints not named start at mid-range",
    )  # fmt: skip
    s.add_argument(
        "--tol", type=cliutil.positive_float, nargs=2, metavar=("POS", "ROT"),
        help="tolerances: position [m], rotation [rad] (service default 1e-5 each)",
    )  # fmt: skip
    s.add_argument(
        "--weights", type=cliutil.non_negative_float, nargs=2, metavar=("POS", "ORI"),
        help="error weights: position, orientation (0 orientation: position only, e.g. for "
        "a 5-DoF arm; service default 1 1)",
    )  # fmt: skip
    s.add_argument(
        "--max-restarts", type=cliutil.non_negative_int, metavar="N",
        help="starts after the seed; when all are tried the answer is NO_IK_SOLUTION, when "
        "the time budget ends first TIMED_OUT (service default 10000)",
    )  # fmt: skip
    s.add_argument(
        "--max-iterations", type=cliutil.positive_int, metavar="N",
        help="iterations per start (service default)",
    )  # fmt: skip
    s.add_argument(
        "--solve-mode", choices=("speed", "distance"), dest="solve_mode",
        help="speed: the first solution; distance: the nearest the seed within the budget "
        "(service default speed)",
    )  # fmt: skip
    s.add_argument("--tip", help="tip frame (default: the model's default tip)")
    s.add_argument(
        "--timeout-ms", type=cliutil.positive_float,
        help="solver time budget [ms] (service default 5)",
    )  # fmt: skip
    s.add_argument("--rng-seed", type=int, help="seed of the random restarts")
    add_task_arguments(s)
    common(s)
    s.set_defaults(func=cmd_solve, check=lambda args: _check(s, args))
    return s


__all__ = ["add_solve_parser", "cmd_solve"]

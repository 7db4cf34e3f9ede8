"""The ``ik solve`` flags of task solves: several tips, per-axis bounds, a posture.

::

    ik solve baxter --task left_gripper X Y Z QX QY QZ QW --task right_gripper X Y Z QX QY QZ QW 2
    ik solve panda --pos 0.4 0.1 0.5 --quat 1 0 0 0 --free-axis rz --bound z 0.002
    ik solve panda --pos ... --quat ... --posture 0 -0.785 0 -2.356 0 1.571 0.785

``--task`` (once per tip, quaternion x y z w, optional weight) replaces ``--pos``/``--quat``/
``--tip``: one solve meets every tip's target. ``--free-axis`` and ``--bound`` are in the target's
own axes unless ``--axes-frame base``.
"""

from __future__ import annotations

import argparse
from typing import Any

from ik_client import cliutil
from ik_client.cliutil import UsageError
from ik_client.tasks import AXES, axes, task


def add_task_arguments(s: argparse.ArgumentParser) -> None:
    """Add the task-solve flags to the ``ik solve`` parser."""
    s.add_argument(
        "--task", action="append", nargs="+", metavar="TIP X Y Z QX QY QZ QW [WEIGHT]",
        help="a tip's target, quaternion x y z w, optional weight (repeat once per tip: one "
        "solve for all of them; instead of --pos/--quat/--tip)",
    )  # fmt: skip
    s.add_argument(
        "--free-axis", action="append", choices=AXES, metavar="AXIS",
        help=f"an axis of the pose error left free, one of {', '.join(AXES)} (repeatable; "
        "rz: any rotation about the tool's z axis)",
    )  # fmt: skip
    s.add_argument(
        "--bound", action="append", nargs=2, metavar=("AXIS", "VALUE"),
        help="a bound on one axis of the pose error [m or rad]: within it counts as met "
        "(repeatable)",
    )  # fmt: skip
    s.add_argument(
        "--axes-frame", choices=("tip", "base"), default="tip",
        help="frame of --free-axis and --bound: the target's own axes (tip, default) or the "
        "base's",
    )  # fmt: skip
    s.add_argument(
        "--posture", type=cliutil.finite_float, nargs="+", metavar="V",
        help="preferred joint values in model order: among the solutions, one near it",
    )  # fmt: skip
    s.add_argument(
        "--posture-weight", type=cliutil.non_negative_float, metavar="W",
        help="the posture's pull (service default 0.01)",
    )  # fmt: skip


def task_kwargs(args: argparse.Namespace) -> dict[str, Any]:
    """``axes``, ``posture`` and ``posture_weight`` for ``IKClient.solve``/``solve_tasks``.

    Raises:
        UsageError: a bound on an unknown axis or not a number >= 0.
    """
    kw: dict[str, Any] = {}
    if args.free_axis or args.bound:
        bounds: dict[str, float] = {}
        for axis, value in args.bound or ():
            if axis not in AXES:
                raise UsageError(f"--bound: unknown axis '{axis}'; the axes are {', '.join(AXES)}")
            bounds[axis] = cliutil.non_negative_float(value)
        kw["axes"] = axes(args.free_axis or (), bounds, args.axes_frame)
    if args.posture is not None:
        kw["posture"] = list(args.posture)
        kw["posture_weight"] = args.posture_weight
    return kw


def tasks_of(given: list[list[str]]) -> list[dict[str, Any]]:
    """``--task TIP X Y Z QX QY QZ QW [WEIGHT]`` values -> ``tasks`` entries.

    Raises:
        UsageError: the wrong number of values, or a value that is not a finite number.
    """
    out = []
    for t in given:
        if len(t) not in (8, 9):
            raise UsageError(f"--task takes TIP X Y Z QX QY QZ QW [WEIGHT], got {' '.join(t)}")
        try:
            v = [cliutil.finite_float(x) for x in t[1:]]
        except argparse.ArgumentTypeError as exc:
            raise UsageError(f"--task {t[0]}: {exc}") from None
        out.append(task(t[0], (v[:3], v[3:7]), v[7] if len(v) == 8 else None))
    return out


def task_result_json(r: Any) -> dict[str, Any]:
    """The ``tasks`` field of ``ik solve --json`` (empty unless a solve of several tips)."""
    if not r.tasks:
        return {}
    return {
        "tasks": [
            {"tip": t.tip, "residual": {"position": t.position, "rotation": t.rotation}}
            for t in r.tasks
        ]
    }


__all__ = ["add_task_arguments", "task_kwargs", "task_result_json", "tasks_of"]

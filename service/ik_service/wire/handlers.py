"""Thin handlers: a checked request dict -> core call -> reply fields. No zenoh, no math.

They are shared by the service process (info, fk, register) and the worker processes (solve).
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import numpy as np
import pinocchio as pin

from ik_service import __version__
from ik_service.errors import InvalidOptions, TooLarge
from ik_service.models import Registry, RobotModel
from ik_service.solver.tasks import AxisBounds, FrameTask, Posture
from ik_service.solver.types import SolveOptions, SolveResult, make_pose, pose_to_lists
from ik_service.wire.codec import body
from ik_service.wire.codes import STATUS_CODES, Code
from ik_service.wire.config import Limits

_STATUS_MESSAGES = {
    Code.SUCCESS: "",
    Code.NO_IK_SOLUTION: "no solution within tolerance; the best approximation is returned",
    Code.TIMED_OUT: "time budget ran out; the best approximation is returned",
}


def info(robot: RobotModel, request_id: Any, service_id: str) -> dict[str, Any]:
    """The info reply of a model (with the answering instance's zenoh id and release)."""
    return info_body(robot.describe(), request_id, service_id)


def info_body(
    described: dict[str, Any], request_id: Any, service_id: str, **extra: Any
) -> dict[str, Any]:
    """The info reply of a model's ``RobotModel.describe()`` (``service``, ``service_version``).

    ``extra``: further fields about the answering instance.
    """
    return body(request_id, **described, service=service_id, service_version=__version__, **extra)


def joints_of(robot: RobotModel, joints: dict[str, Any], what: str) -> np.ndarray:
    """Joint values (model order) from a ``{name, position}`` map.

    Raises:
        InvalidSeed, JointNotFound: see :meth:`RobotModel.values_from_named`.
    """
    return robot.values_from_named(list(joints["name"]), list(joints["position"]), what)


def fk(robot: RobotModel, request: dict[str, Any]) -> dict[str, Any]:
    """The fk reply: the tip's world pose at the given joints."""
    tip = robot.check_tip(request.get("tip"))
    values = joints_of(robot, request["joints"], "joints")
    position, orientation = pose_to_lists(robot.fk(values, tip))
    return body(
        request.get("request_id"),
        pose={"position": position, "orientation": orientation},
        tip=tip,
    )


OPTION_FIELDS = (
    "tolerance",
    "weights",
    "timeout_ms",
    "max_iterations",
    "mode",
    "rng_seed",
    "max_restarts",
)
"""Request fields that map onto :class:`SolveOptions`."""

_CACHED_FIELDS = tuple(f for f in OPTION_FIELDS if f != "rng_seed")

_OPTIONS_CACHE: dict[Any, SolveOptions] = {}


def options(request: dict[str, Any], limits: Limits, record: bool = False) -> SolveOptions:
    """Map a solve request's fields onto :class:`SolveOptions` (cached: options are frozen).

    Raises:
        InvalidOptions: on a value outside its range (including the service's limits).
    """
    base = base_options(request, limits, record)
    rng_seed = request.get("rng_seed")
    return base.with_rng_seed(rng_seed)


def base_options(request: dict[str, Any], limits: Limits, record: bool = False) -> SolveOptions:
    """:func:`options` without the request's ``rng_seed`` (cached per distinct option set).

    Clients often send a new ``rng_seed`` with every request, so the cache leaves it out and
    :meth:`SolveOptions.with_rng_seed` adds it.

    Raises:
        InvalidOptions: on a value outside its range (including the service's limits).
    """
    if not any(f in request for f in _CACHED_FIELDS):
        key: tuple[Any, ...] = (record,)
    else:
        key = (record, *(_freeze(request.get(f)) for f in _CACHED_FIELDS))
    cached = _OPTIONS_CACHE.get(key)
    if cached is None:
        cached = _options(request, limits, record)
        if len(_OPTIONS_CACHE) > 1024:
            _OPTIONS_CACHE.clear()
        _OPTIONS_CACHE[key] = cached
    return cached


def _freeze(value: Any) -> Any:
    if isinstance(value, dict):
        return tuple(sorted((k, _freeze(v)) for k, v in value.items()))
    if isinstance(value, list):
        return tuple(_freeze(v) for v in value)
    return value


def _options(request: dict[str, Any], limits: Limits, record: bool) -> SolveOptions:
    kw: dict[str, Any] = {"record": record}
    tol = request.get("tolerance") or {}
    if "position" in tol:
        kw["position_tolerance"] = float(tol["position"])
    if "rotation" in tol:
        kw["rotation_tolerance"] = float(tol["rotation"])
    weights = request.get("weights") or {}
    if "position" in weights:
        kw["position_weight"] = float(weights["position"])
    if "orientation" in weights:
        kw["orientation_weight"] = float(weights["orientation"])
    if "timeout_ms" in request:
        timeout = float(request["timeout_ms"])
        if not (math.isfinite(timeout) and timeout <= limits.max_timeout_ms):
            raise InvalidOptions(
                f"timeout_ms must be in (0, {limits.max_timeout_ms:g}] ms, "
                f"got {request['timeout_ms']!r}"
            )
        kw["timeout_ms"] = timeout
    if "max_iterations" in request:
        iters = int(request["max_iterations"])
        if iters > limits.max_iterations:
            raise InvalidOptions(
                f"max_iterations must be in [1, {limits.max_iterations}], got {iters}"
            )
        kw["max_iterations"] = iters
    if "max_restarts" in request:
        restarts = int(request["max_restarts"])
        if restarts > limits.max_restarts:
            raise InvalidOptions(
                f"max_restarts must be in [0, {limits.max_restarts}], got {restarts}"
            )
        kw["max_restarts"] = restarts
    if "mode" in request:
        kw["mode"] = request["mode"]
    return SolveOptions(**kw)


def check_work(n_targets: int, timeout_ms: float, limits: Limits) -> float:
    """The solver time a request asks for, checked against ``limits.max_work_ms``.

    Work is ``n_targets x timeout_ms``: an unreachable target spends its whole budget, so this is
    what the request may hold the workers for.

    Returns:
        The work [ms].

    Raises:
        TooLarge: over the limit; the message says how to split the request.
    """
    work = n_targets * timeout_ms
    if work <= limits.max_work_ms:
        return work
    per = int(limits.max_work_ms // timeout_ms)
    if per >= 1:
        hint = (
            f"split it into requests of at most {per} targets at timeout_ms {timeout_ms:g}, "
            "or lower timeout_ms"
        )
    else:
        hint = f"lower timeout_ms to at most {limits.max_work_ms:g}"
    raise TooLarge(
        f"request work ({n_targets} targets x {timeout_ms:g} ms of solver time) [ms]",
        round(work),
        round(limits.max_work_ms),
        f"{hint} (limits.max_work_ms)",
    )


def deadline_ms(
    request: dict[str, Any], n_targets: int, timeout_ms: float, limits: Limits
) -> float:
    """How long after its arrival a request's work may still start [ms].

    The request's ``deadline_ms`` if it gives one (the longest its client waits), else
    ``n_targets x timeout_ms + limits.deadline_margin_ms`` (its work done one target after the
    other, plus a margin). No target searches past it; work with no time left is answered
    TIMED_OUT without being started.
    A ``deadline_ms`` over ``limits.max_deadline_ms`` is cut to it.

    Raises:
        InvalidOptions: a ``deadline_ms`` shorter than ``timeout_ms`` (nothing could end by it).
    """
    given = request.get("deadline_ms")
    if given is None:
        return n_targets * timeout_ms + limits.deadline_margin_ms
    value = float(given)
    if not (math.isfinite(value) and value >= timeout_ms):
        raise InvalidOptions(
            f"deadline_ms must be at least timeout_ms ({timeout_ms:g} ms): no solve could end "
            f"before a shorter one; got {given!r}"
        )
    return min(value, limits.max_deadline_ms)


def seed(robot: RobotModel, request: dict[str, Any]) -> np.ndarray | None:
    """The seed's joint values, or None when the request has none."""
    s = request.get("seed")
    return None if s is None else joints_of(robot, s, "seed")


class TaskExtras(NamedTuple):
    """The options of a solve request that make it a task solve (``IKSolver.solve_tasks``)."""

    bounds: AxisBounds | None
    posture: Posture | None


def is_task_solve(request: dict[str, Any]) -> bool:
    """True when a solve request has ``tasks``, a ``posture`` or ``tolerance.axes``."""
    return "tasks" in request or "posture" in request or "axes" in (request.get("tolerance") or {})


def task_extras(robot: RobotModel, request: dict[str, Any]) -> TaskExtras | None:
    """Per-axis bounds and posture of a request, or None when it has neither nor ``tasks``.

    Raises:
        InvalidOptions: a bad bound or posture weight. InvalidSeed, JointNotFound: a bad posture.
    """
    axes = (request.get("tolerance") or {}).get("axes")
    post = request.get("posture")
    if not is_task_solve(request):
        return None
    bounds = None
    if axes is not None:
        bounds = AxisBounds.of(axes.get("bounds"), axes.get("free", ()), axes.get("frame", "tip"))
    posture = None
    if post is not None:
        values = joints_of(robot, post["joints"], "posture")
        posture = Posture(values, float(post.get("weight", Posture.weight)))
    return TaskExtras(bounds, posture)


def frame_tasks(
    request: dict[str, Any],
    target: dict[str, Any] | None,
    tip: str,
    where: str = "target",
) -> list[FrameTask]:
    """The tip targets of a task solve: the request's ``tasks``, else ``target`` at ``tip``.

    Raises:
        InvalidTarget: a target that is not finite or unit, or a bad weight.
    """
    if target is not None:
        return [FrameTask(tip, target_pose(target, where))]
    return [
        FrameTask(
            t["tip"], target_pose(t["target"], f"tasks[{i}].target"), float(t.get("weight", 1.0))
        )
        for i, t in enumerate(request["tasks"])
    ]


def result_fields(result: SolveResult) -> dict[str, Any]:
    """The solve-result fields of a :class:`SolveResult` (code, solution, residuals, counts)."""
    code = STATUS_CODES[result.status]
    return {
        "error_code": int(code),
        "error_name": code.name,
        "message": _STATUS_MESSAGES[code],
        "status": result.status.value,
        "solution": {
            "name": list(result.joint_names),
            "position": np.asarray(result.values, dtype=float).tolist(),
        },
        "residual": {
            "position": float(result.position_residual),
            "rotation": float(result.rotation_residual),
        },
        "iterations": int(result.iterations),
        "restarts": int(result.restarts),
        "solve_us": float(result.elapsed_s) * 1e6,
        "tip": result.tip,
    } | _task_fields(result)


def _task_fields(result: SolveResult) -> dict[str, Any]:
    if not result.tasks:
        return {}
    return {
        "tasks": [
            {"tip": t.tip, "residual": {"position": t.position, "rotation": t.rotation}}
            for t in result.tasks
        ]
    }


def target_pose(target: dict[str, Any], what: str = "target") -> pin.SE3:
    """A pose map -> ``pin.SE3``, with the checks and messages of :func:`make_pose`.

    The schema already guarantees three and four numbers; this fast path checks finiteness and
    the quaternion norm in plain Python and builds the pose with ``pin.XYZQUATToSE3`` on the
    normalised quaternion (cheaper than a rotation matrix built in numpy: ``bench/RESULTS.md``);
    every rejected input falls back to :func:`make_pose`, so the error raised is the core's.

    Raises:
        InvalidTarget: on NaN, inf, or a zero or non-unit quaternion.
    """
    position, orientation = target["position"], target["orientation"]
    try:
        x, y, z, w = (float(v) for v in orientation)
        px, py, pz = (float(v) for v in position)
    except (TypeError, ValueError):
        return make_pose(position, orientation, what)
    n2 = x * x + y * y + z * z + w * w
    if not (math.isfinite(n2) and math.isfinite(px + py + pz) and abs(math.sqrt(n2) - 1.0) <= 1e-3):
        return make_pose(
            position, orientation, what
        )  # raises InvalidTarget with the core's message
    s = 1.0 / math.sqrt(n2)
    return pin.XYZQUATToSE3([px, py, pz, x * s, y * s, z * s, w * s])


def register(
    registry: Registry,
    model_id: str,
    request: dict[str, Any],
    limits: Limits,
    check_count: bool = False,
) -> RobotModel:
    """Build a model from a register request and add it.

    Args:
        registry: where to add it.
        model_id: the new id.
        request: a checked register request.
        limits: size limits (``max_urdf_bytes`` and the other URDF bounds, ``max_models``).
        check_count: enforce ``max_models`` (the service process does; workers follow it).

    Raises:
        ModelExists, InvalidModel, TooLarge, JointNotFound, FrameNotFound: from the model builders.
    """
    from ik_service.models import model_from_urdf

    if model_id in registry:
        from ik_service.errors import ModelExists

        raise ModelExists(model_id)
    robot = model_from_urdf(
        model_id,
        request["urdf"],
        request["tip"],
        request.get("lock", ()),
        tips=request.get("tips", ()),
        limits=limits.urdf(),
        description=request.get("description", ""),
        unlock=request.get("unlock", ()),
        measured_tolerance=limits.measured_tolerance,
    )
    if check_count and len(registry) >= limits.max_models:
        from ik_service.errors import TooLarge

        raise TooLarge("model count", len(registry) + 1, limits.max_models)
    return registry.add(robot)


__all__ = [
    "base_options",
    "check_work",
    "deadline_ms",
    "fk",
    "frame_tasks",
    "info",
    "is_task_solve",
    "joints_of",
    "options",
    "register",
    "result_fields",
    "seed",
    "target_pose",
    "task_extras",
]

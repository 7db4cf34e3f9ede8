"""Request pieces of task solves: several tips at once, a posture, per-axis tolerance bounds.

::

    from ik_client.tasks import axes, task

    with IKClient() as ik:
        # both grippers of baxter in one solve
        r = ik.solve_tasks("baxter", [task("left_gripper", left), task("right_gripper", right)])
        # a tool free to spin about its own z axis, kept near a rest posture
        r = ik.solve("panda", pose, axes=axes(free=["rz"]), posture=rest, posture_weight=0.01)
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from typing import TYPE_CHECKING, Any

from ik_client.types import SolveResult, as_joints, as_pose, solve_options

AXES = ("x", "y", "z", "rx", "ry", "rz")
"""The axes of a pose error: position [m], then rotation [rad]."""


def axes(
    free: Sequence[str] = (), bounds: Mapping[str, float] | None = None, frame: str = "tip"
) -> dict[str, Any]:
    """The ``tolerance.axes`` field: free axes and per-axis bounds, in the tip or base frame.

    An axis whose error is within its bound (x y z [m], rx ry rz [rad]) counts as met; a free axis
    is unconstrained (``free=["rz"]`` with ``frame="tip"``: any rotation about the tool's z axis).

    Raises:
        ValueError: an unknown axis name (the service checks the values).
    """
    unknown = [a for a in (*free, *(bounds or {})) if a not in AXES]
    if unknown:
        raise ValueError(f"unknown axes {unknown}; the axes are {list(AXES)}")
    out: dict[str, Any] = {"frame": frame}
    if free:
        out["free"] = list(free)
    if bounds:
        out["bounds"] = {k: float(v) for k, v in bounds.items()}
    return out


def task(tip: str, pose: Any, weight: float | None = None) -> dict[str, Any]:
    """One entry of a ``tasks`` list: a tip, its target and an optional weight (default 1).

    ``pose``: whatever :func:`~ik_client.types.as_pose` takes.
    """
    out: dict[str, Any] = {"tip": tip, "target": as_pose(pose)}
    if weight is not None:
        out["weight"] = float(weight)
    return out


def task_fields(
    names: Sequence[str] | None,
    tolerance: dict[str, Any] | None,
    axes_field: dict[str, Any] | None,
    posture: Any,
    posture_weight: float | None,
) -> dict[str, Any]:
    """The ``tolerance.axes`` and ``posture`` fields of a request (merged into ``tolerance``).

    Args:
        names: the model's joint names (for a posture given as a list), or None.
        tolerance: the request's ``tolerance`` map so far, or None.
        axes_field: from :func:`axes`, or None.
        posture: joint values (``{name: value}`` or a list in model order), or None.
        posture_weight: the posture's weight, or None (the service's default).
    """
    out: dict[str, Any] = {}
    if axes_field is not None:
        out["tolerance"] = {**(tolerance or {}), "axes": axes_field}
    if posture is not None:
        p: dict[str, Any] = {"joints": as_joints(posture, names)}
        if posture_weight is not None:
            p["weight"] = float(posture_weight)
        out["posture"] = p
    return out


class TaskSolves:
    """The task-solve methods of :class:`~ik_client.IKClient`.

    ``IKClient`` provides ``_seed``, ``_names`` and ``_solve_one``.
    """

    if TYPE_CHECKING:  # provided by IKClient

        def _seed(self, model: str, seed: Any) -> dict[str, Any]: ...

        def _names(self, model: str) -> list[str]: ...

        def _solve_one(
            self, model: str, body: dict[str, Any], timeout: float | None, timeout_ms: float | None
        ) -> SolveResult: ...

    def solve_tasks(
        self,
        model: str,
        tasks: Iterable[dict[str, Any]],
        *,
        seed: Any = None,
        timeout: float | None = None,
        axes: dict[str, Any] | None = None,
        posture: Any = None,
        posture_weight: float | None = None,
        **options: Any,
    ) -> SolveResult:
        """Solve for several tips at once (``tasks``: :func:`ik_client.tasks.task` entries).

        Success is every tip within the tolerances; ``result.tasks`` holds each tip's residuals
        and ``position_residual``/``rotation_residual`` the worst tip's. ``seed``, ``timeout``,
        ``axes``, ``posture``, ``posture_weight`` and the ``options`` (``timeout_ms``,
        ``tolerance``, ``weights``, ``mode``, ``rng_seed``, ``max_iterations``) are as in
        :meth:`solve`.
        """
        tolerance, weights = options.pop("tolerance", None), options.pop("weights", None)
        body = self._seed(model, seed) | solve_options(tolerance, weights, **options)
        body |= self._task_fields(model, body, axes, posture, posture_weight)
        body["tasks"] = list(tasks)
        return self._solve_one(model, body, timeout, options.get("timeout_ms"))

    def _task_fields(
        self, model: str, body: dict[str, Any], axes: Any, posture: Any, weight: float | None
    ) -> dict[str, Any]:
        names = None if posture is None or isinstance(posture, dict) else self._names(model)
        return task_fields(names, body.get("tolerance"), axes, posture, weight)


__all__ = ["AXES", "TaskSolves", "axes", "task", "task_fields"]

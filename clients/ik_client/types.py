"""Typed results of the client (plain dataclasses built from the wire replies)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, NamedTuple

from ik_client.errors import CODES, error_for


@dataclass(frozen=True)
class Pose:
    """A world pose: ``position`` [m] and unit quaternion ``orientation`` [qx, qy, qz, qw]."""

    position: tuple[float, float, float]
    orientation: tuple[float, float, float, float]

    def to_wire(self) -> dict[str, list[float]]:
        """The wire map ``{position, orientation}``."""
        return {
            "position": [float(x) for x in self.position],
            "orientation": [float(x) for x in self.orientation],
        }

    @classmethod
    def from_wire(cls, m: dict[str, Any]) -> Pose:
        """From a wire pose map."""
        p, q = m["position"], m["orientation"]
        return cls(
            (float(p[0]), float(p[1]), float(p[2])),
            (float(q[0]), float(q[1]), float(q[2]), float(q[3])),
        )


@dataclass(frozen=True)
class JointSpec:
    """One joint: limits [rad] or [m] (``+-inf`` when unbounded), velocity [rad/s] or [m/s]."""

    name: str
    type: str
    lower: float
    upper: float
    velocity: float


@dataclass(frozen=True)
class ModelInfo:
    """A model's description (the info reply).

    ``service`` is the answering instance's zenoh id, ``service_version`` its release; ``raw``
    the whole reply map.
    """

    model: str
    joints: tuple[JointSpec, ...]
    tips: tuple[str, ...]
    default_tip: str
    frames: tuple[str, ...]
    description: str = ""
    source: str = ""
    service: str = ""
    service_version: str = ""
    raw: dict[str, Any] = field(default_factory=dict, repr=False, compare=False)

    @property
    def joint_names(self) -> list[str]:
        """Joint names in model order."""
        return [j.name for j in self.joints]

    @property
    def dof(self) -> int:
        """Number of joints."""
        return len(self.joints)

    @classmethod
    def from_wire(cls, r: dict[str, Any]) -> ModelInfo:
        """From an info (or register) reply."""

        def lim(x: Any, default: float) -> float:
            return default if x is None else float(x)

        return cls(
            model=r["model"],
            joints=tuple(
                JointSpec(
                    j["name"],
                    j["type"],
                    lim(j["lower"], -math.inf),
                    lim(j["upper"], math.inf),
                    float(j["velocity"]),
                )
                for j in r["joints"]
            ),
            tips=tuple(r["tips"]),
            default_tip=r["default_tip"],
            frames=tuple(r["frames"]),
            description=r.get("description", ""),
            source=r.get("source", ""),
            service=r.get("service", ""),
            service_version=str(r.get("service_version", "")),
            raw=r,
        )

    def to_json(self) -> dict[str, Any]:
        """Every field of the reply it was built from (without the envelope), for JSON output.

        Unbounded limits are ``null``; fields this client does not know are kept too.
        """
        envelope = ("v", "request_id", "error_code", "error_name", "message")
        return {k: v for k, v in self.raw.items() if k not in envelope}


@dataclass(frozen=True)
class FKResult:
    """Forward kinematics: the tip's world pose."""

    pose: Pose
    tip: str


@dataclass(frozen=True)
class Unregistered:
    """The reply to an unregister request.

    Attributes:
        model: the model id removed.
        sessions_closed: open sessions of it that the answering instance closed.
        service: zenoh id of the answering instance.
    """

    model: str
    sessions_closed: int
    service: str

    @classmethod
    def from_wire(cls, r: dict[str, Any]) -> Unregistered:
        """From an unregister reply map."""
        return cls(str(r["model"]), int(r.get("sessions_closed", 0)), str(r.get("service", "")))


class TaskResidual(NamedTuple):
    """One tip's residuals in a solve of several tips."""

    tip: str
    position: float
    """[m]"""
    rotation: float
    """[rad]"""


@dataclass(eq=False)
class SolveResult:
    """One solve's outcome.

    Attributes:
        code: wire error code (1 SUCCESS, -31 NO_IK_SOLUTION, -6 TIMED_OUT, or a request error in
            a batch).
        name: wire error name.
        message: explanation ("" on success).
        status: ``solved``, ``no_solution``, ``timed_out`` (None for a rejected batch item).
        joint_names: names of ``positions``.
        positions: the solution (or best approximation) [rad] or [m].
        position_residual: position error norm [m].
        rotation_residual: rotation error norm [rad].
        iterations: solver iterations.
        restarts: solver restarts.
        solve_us: solver time [us].
        tip: tip frame solved for (the first tip of a solve of several).
        tasks: per-tip residuals of a solve of several tips (``(tip, position [m], rotation
            [rad])``), empty otherwise.
    """

    code: int
    name: str
    message: str
    status: str | None = None
    joint_names: tuple[str, ...] = ()
    positions: tuple[float, ...] = ()
    position_residual: float = math.nan
    rotation_residual: float = math.nan
    iterations: int = 0
    restarts: int = 0
    solve_us: float = math.nan
    tip: str = ""
    tasks: tuple[TaskResidual, ...] = ()
    raw: dict[str, Any] = field(default_factory=dict, repr=False)

    @property
    def success(self) -> bool:
        """True when solved within tolerance."""
        return self.code == CODES["SUCCESS"]

    @property
    def solution(self) -> dict[str, float]:
        """The solution as ``{joint name: value}``."""
        return dict(zip(self.joint_names, self.positions, strict=True))

    def raise_for_status(self) -> SolveResult:
        """Return self when solved; raise the typed error (NoSolutionError, ...) otherwise."""
        if not self.success:
            raise error_for(
                self.raw
                or {"error_code": self.code, "error_name": self.name, "message": self.message}
            )
        return self

    @classmethod
    def from_wire(cls, r: dict[str, Any]) -> SolveResult:
        """From one solve result map."""
        sol = r.get("solution") or {}
        res = r.get("residual") or {}
        return cls(
            code=int(r["error_code"]),
            name=str(r["error_name"]),
            message=str(r.get("message", "")),
            status=r.get("status"),
            joint_names=tuple(sol.get("name", ())),
            positions=tuple(sol.get("position", ())),  # msgpack floats already
            position_residual=float(res.get("position", math.nan)),
            rotation_residual=float(res.get("rotation", math.nan)),
            iterations=int(r.get("iterations", 0)),
            restarts=int(r.get("restarts", 0)),
            solve_us=float(r.get("solve_us", math.nan)),
            tip=str(r.get("tip", "")),
            tasks=tuple(
                TaskResidual(
                    str(t["tip"]),
                    float(t["residual"]["position"]),
                    float(t["residual"]["rotation"]),
                )
                for t in r.get("tasks", ())
            ),
            raw=r,
        )


def as_pose(target: Any) -> dict[str, list[float]]:
    """A target given as Pose, ``(position, orientation)`` or a wire map -> the wire map."""
    if isinstance(target, Pose):
        return target.to_wire()
    if isinstance(target, dict):
        return {"position": list(target["position"]), "orientation": list(target["orientation"])}
    position, orientation = target
    return {
        "position": [float(x) for x in position],
        "orientation": [float(x) for x in orientation],
    }


def as_joints(values: Any, names: Sequence[str] | None = None) -> dict[str, list[Any]]:
    """Joint values given as ``{name: value}``, or a sequence (with ``names``) -> wire joints."""
    if isinstance(values, dict):
        if "name" in values and "position" in values:
            return {
                "name": list(values["name"]),
                "position": [float(x) for x in values["position"]],
            }
        return {"name": list(values), "position": [float(x) for x in values.values()]}
    if names is None:
        raise ValueError("joint values as a list need the model's joint names")
    return {"name": list(names), "position": [float(x) for x in values]}


def quat_from_rpy(roll: float, pitch: float, yaw: float) -> tuple[float, float, float, float]:
    """The unit quaternion ``(x, y, z, w)`` of roll, pitch, yaw [rad] as URDF's ``rpy``.

    Fixed axes: ``R = Rz(yaw) Ry(pitch) Rx(roll)`` (roll about x first).
    """
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return (
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
        cr * cp * cy + sr * sp * sy,
    )


def rpy_from_quat(q: Sequence[float]) -> tuple[float, float, float]:
    """Roll, pitch, yaw [rad] (as :func:`quat_from_rpy`) of a unit quaternion ``(x, y, z, w)``."""
    x, y, z, w = (float(v) for v in q)
    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x))))
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return roll, pitch, yaw


def quat_xyzw(q: Sequence[float], order: str = "xyzw") -> tuple[float, float, float, float]:
    """A quaternion given in ``order`` (``xyzw`` or ``wxyz``) as ``(x, y, z, w)``.

    Raises:
        ValueError: on another order or not four values.
    """
    if len(q) != 4:
        raise ValueError(f"a quaternion has 4 values, got {len(q)}")
    a, b, c, d = (float(v) for v in q)
    if order == "xyzw":
        return a, b, c, d
    if order == "wxyz":
        return b, c, d, a
    raise ValueError(f"quaternion order must be 'xyzw' or 'wxyz', got {order!r}")


def solve_options(tolerance: Any = None, weights: Any = None, **options: Any) -> dict[str, Any]:
    """The option fields of a solve request; options that are None are left out.

    Args:
        tolerance: ``(position [m], rotation [rad])`` or ``{"position", "rotation"}``.
        weights: ``(position, orientation)`` or ``{"position", "orientation"}``.
        options: further fields as they go on the wire (``tip``, ``timeout_ms``, ``mode``, ...).
    """
    body = {k: v for k, v in options.items() if v is not None}
    if tolerance is not None:
        body["tolerance"] = (
            dict(tolerance)
            if isinstance(tolerance, dict)
            else {"position": tolerance[0], "rotation": tolerance[1]}
        )
    if weights is not None:
        body["weights"] = (
            dict(weights)
            if isinstance(weights, dict)
            else {"position": weights[0], "orientation": weights[1]}
        )
    return body


__all__ = [
    "FKResult",
    "JointSpec",
    "ModelInfo",
    "Pose",
    "SolveResult",
    "TaskResidual",
    "Unregistered",
    "as_joints",
    "as_pose",
    "quat_from_rpy",
    "quat_xyzw",
    "rpy_from_quat",
    "solve_options",
]

"""Typed inputs and outputs of the numerical IK solver."""

from __future__ import annotations

import dataclasses
import enum
import math
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
import pinocchio as pin

from ik_service.errors import InvalidOptions, InvalidTarget
from ik_service.numerics.records import record
from ik_service.solver.kernel import KernelParams
from ik_service.solver.tasks import TaskResidual

ErrorConvention = Literal["world", "body"]
StepForm = Literal["task", "joint"]
Damping = Literal["adaptive", "fixed"]
Mode = Literal["speed", "distance"]


class Status(enum.Enum):
    """Outcome of a solve."""

    SOLVED = "solved"
    """A configuration within limits meets both tolerances."""
    NO_SOLUTION = "no_solution"
    """The budget (iterations and restarts) ran out; the best approximation is returned."""
    TIMED_OUT = "timed_out"
    """The time budget ran out; the best approximation is returned."""


@dataclass(frozen=True)
class SolveOptions:
    """Options of one solve.

    Attributes:
        position_tolerance: max norm of the position error [m] for success.
        rotation_tolerance: max norm of the rotation error [rad] for success.
        max_iterations: iterations per attempt (one attempt = one start configuration).
        max_restarts: attempts after the first; the time budget usually ends the search first.
        timeout_ms: time budget of the whole solve [ms].
        position_weight: weight of the position rows [1/m].
        orientation_weight: weight of the rotation rows [1/rad]; 0 solves position only.
        mode: ``speed`` returns the first solution; ``distance`` spends the time budget and
            returns the solution nearest the seed (TRAC-IK's Distance mode).
        rng_seed: seed of the random restarts (a solve is deterministic for a given seed, up to
            the time budget).
        error: pose-error convention, ``world`` (``[p_d - p; Log(R_d R^T)]``, world-aligned) or
            ``body`` (``Log(T^-1 T_d)`` in the tip frame).
        step: DLS step form, ``task`` (``J^T (J J^T + rho I)^-1 e``) or ``joint``
            (``(J^T J + rho I)^-1 J^T e``).
        damping: ``adaptive`` Levenberg-Marquardt (``rho = lm_lambda * E + rho_min``, Sugihara
            2011, raised on a failed step) or ``fixed`` (``rho`` constant).
        rho: damping of the fixed mode, and the floor ``rho_min`` of the adaptive mode.
        lm_lambda: scale of the error-dependent damping in the adaptive mode.
        alpha: step size, ``0 < alpha <= 1``.
        record: keep the per-iteration convergence trace in the result.
        first_start: index of the first start configuration used, in the order seed (0), seed
            database neighbours (1-6), random; a caller that already tried the first k starts
            (the service's bounded first pass) resumes the search with ``first_start=k``.

    """

    position_tolerance: float = 1e-5
    rotation_tolerance: float = 1e-5
    max_iterations: int = 60
    max_restarts: int = 10_000
    timeout_ms: float = 5.0
    position_weight: float = 1.0
    orientation_weight: float = 1.0
    mode: Mode = "speed"
    rng_seed: int | None = None
    error: ErrorConvention = "world"
    step: StepForm = "task"
    damping: Damping = "adaptive"
    rho: float = 1e-6
    lm_lambda: float = 1.0
    alpha: float = 1.0
    record: bool = False
    first_start: int = 0

    def __post_init__(self) -> None:
        def positive(name: str, value: float, allow_zero: bool = False) -> None:
            ok = math.isfinite(value) and (value >= 0 if allow_zero else value > 0)
            if not ok:
                rule = ">= 0" if allow_zero else "> 0"
                raise InvalidOptions(f"{name} must be a finite number {rule}, got {value!r}")

        positive("position_tolerance", self.position_tolerance)
        positive("rotation_tolerance", self.rotation_tolerance)
        positive("timeout_ms", self.timeout_ms)
        positive("position_weight", self.position_weight, allow_zero=True)
        positive("orientation_weight", self.orientation_weight, allow_zero=True)
        positive("rho", self.rho, allow_zero=self.damping == "adaptive")
        positive("lm_lambda", self.lm_lambda, allow_zero=True)
        if self.position_weight == 0 and self.orientation_weight == 0:
            raise InvalidOptions("position_weight and orientation_weight cannot both be 0")
        if not (0 < self.alpha <= 1):
            raise InvalidOptions(f"alpha must be in (0, 1], got {self.alpha!r}")
        if not (isinstance(self.max_iterations, int) and 1 <= self.max_iterations <= 100_000):
            raise InvalidOptions(
                f"max_iterations must be in [1, 100000], got {self.max_iterations!r}"
            )
        if not (isinstance(self.first_start, int) and 0 <= self.first_start <= 1_000_000):
            raise InvalidOptions(f"first_start must be in [0, 1000000], got {self.first_start!r}")
        if not (isinstance(self.max_restarts, int) and 0 <= self.max_restarts <= 1_000_000):
            raise InvalidOptions(f"max_restarts must be in [0, 1000000], got {self.max_restarts!r}")
        choices: dict[str, tuple[str, ...]] = {
            "mode": ("speed", "distance"),
            "error": ("world", "body"),
            "step": ("task", "joint"),
            "damping": ("adaptive", "fixed"),
        }
        for name, valid in choices.items():
            if getattr(self, name) not in valid:
                raise InvalidOptions(
                    f"{name} must be one of {list(valid)}, got {getattr(self, name)!r}"
                )
        # The compiled kernel's options, built once (see kernel.solve_chain).
        kernel_params = KernelParams(
            self.position_weight,
            self.orientation_weight,
            self.position_tolerance,
            self.rotation_tolerance,
            self.lm_lambda,
            self.rho,
            self.alpha,
            self.max_iterations,
            self.mode == "distance",
        )
        object.__setattr__(self, "kernel_params", kernel_params)
        object.__setattr__(self, "kernel_record", record(kernel_params))

    def with_rng_seed(self, rng_seed: int | None) -> SolveOptions:
        """These options with another ``rng_seed``.

        ``rng_seed`` is not validated (any integer or None) and every other field is this one's,
        already checked, so the copy skips :meth:`__post_init__`: requests that each bring their
        own seed reuse cached options at the cost of a dict copy.
        """
        if rng_seed == self.rng_seed:
            return self
        out = object.__new__(SolveOptions)
        out.__dict__.update(self.__dict__)
        out.__dict__["rng_seed"] = rng_seed
        return out

    kernel_params: KernelParams = field(init=False, repr=False, compare=False)
    kernel_record: np.ndarray = field(init=False, repr=False, compare=False)
    """:attr:`kernel_params` as the record the kernel takes."""


@dataclass(frozen=True)
class IterationRecord:
    """One solver iteration of the convergence trace."""

    attempt: int
    position_error: float
    rotation_error: float
    damping: float


@dataclass
class SolveResult:
    """Outcome of a solve.

    Attributes:
        joint_names: names in the order of ``values``.
        values: joint values [rad] or [m]; always within limits.
        status: see :class:`Status`.
        position_residual: norm of the world-frame position error [m].
        rotation_residual: norm of the world-frame rotation error ``Log(R_d R^T)`` [rad].
        iterations: iterations over all attempts.
        restarts: attempts after the first.
        elapsed_s: wall time of the solve [s].
        tip: the tip frame solved for.
        trace: per-iteration records when ``SolveOptions.record`` is set.
        tasks: per-tip residuals of a task solve (``IKSolver.solve_tasks``); empty otherwise.

    """

    joint_names: list[str]
    values: np.ndarray
    status: Status
    position_residual: float
    rotation_residual: float
    iterations: int
    restarts: int
    elapsed_s: float
    tip: str
    trace: list[IterationRecord] = field(default_factory=list)
    tasks: list[TaskResidual] = field(default_factory=list)

    @property
    def success(self) -> bool:
        """True when the status is SOLVED."""
        return self.status is Status.SOLVED

    def to_dict(self) -> dict[str, Any]:
        """Plain-data form (joint values as a list)."""
        out: dict[str, Any] = {
            "joint_names": list(self.joint_names),
            "values": [float(x) for x in self.values],
            "status": self.status.value,
            "success": self.success,
            "position_residual": self.position_residual,
            "rotation_residual": self.rotation_residual,
            "iterations": self.iterations,
            "restarts": self.restarts,
            "elapsed_s": self.elapsed_s,
            "tip": self.tip,
        }
        if self.tasks:
            out["tasks"] = [dataclasses.asdict(t) for t in self.tasks]
        return out


def parse_pose(
    position: Any, orientation: Any, what: str = "target"
) -> tuple[np.ndarray, np.ndarray]:
    """Check a position ``[x, y, z]`` [m] and quaternion ``[qx, qy, qz, qw]``; return ``(R, p)``.

    Plain Python on the 7 numbers (no numpy on the way in): it runs for every target of a stream.

    Raises:
        InvalidTarget: if a value is not finite, the sizes are wrong, or the quaternion is zero or
            not unit length (``| |q| - 1 | > 1e-3``; it is normalised within that band).
    """
    if isinstance(position, str | bytes) or isinstance(orientation, str | bytes):
        raise InvalidTarget(f"{what}: position and orientation must be lists of numbers")
    try:
        p = [float(v) for v in position]
        quat = [float(v) for v in orientation]
    except (TypeError, ValueError) as exc:
        raise InvalidTarget(f"{what}: position and orientation must be lists of numbers") from exc
    if len(p) != 3:
        raise InvalidTarget(f"{what}: position must have 3 values [x, y, z], got {len(p)}")
    if len(quat) != 4:
        raise InvalidTarget(
            f"{what}: orientation must have 4 values [qx, qy, qz, qw], got {len(quat)}"
        )
    if not all(math.isfinite(v) for v in (*p, *quat)):
        raise InvalidTarget(f"{what}: position and orientation must be finite (no NaN or inf)")
    norm = math.sqrt(sum(v * v for v in quat))
    if norm < 1e-9:
        raise InvalidTarget(f"{what}: orientation quaternion is zero; give a unit quaternion")
    if abs(norm - 1.0) > 1e-3:
        raise InvalidTarget(
            f"{what}: orientation quaternion has norm {norm:.6g}; "
            "it must be unit length (within 1e-3)"
        )
    x, y, z, w = (v / norm for v in quat)
    R = np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )
    return R, np.array(p)


def make_pose(position: Any, orientation: Any, what: str = "target") -> pin.SE3:
    """Build a pose from a position ``[x, y, z]`` [m] and a quaternion ``[qx, qy, qz, qw]``.

    Raises:
        InvalidTarget: see :func:`parse_pose`.
    """
    R, p = parse_pose(position, orientation, what)
    return pin.SE3(R, p)


def pose_to_lists(pose: pin.SE3) -> tuple[list[float], list[float]]:
    """Pose -> (position ``[x, y, z]``, quaternion ``[qx, qy, qz, qw]`` with ``qw >= 0``)."""
    q = pin.Quaternion(pose.rotation).coeffs()  # x, y, z, w
    if q[3] < 0:
        q = -q
    return [float(v) for v in pose.translation], [float(v) for v in q]

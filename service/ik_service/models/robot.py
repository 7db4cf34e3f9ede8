"""A robot model ready for IK: a reduced Pinocchio model, its joints, limits and tips.

The API speaks *joint values*: one number per degree of freedom (radians or metres), in the order
of :attr:`RobotModel.joint_names`. Pinocchio's configuration ``q`` differs for continuous joints
(``nq = 2``: cos and sin); :meth:`RobotModel.to_q` and :meth:`RobotModel.to_values` convert.

Sharing. One model serves every thread of a process at once (the service's zenoh callbacks, its
in-process solver, session tick threads, status queries), so it is immutable after construction:
a frozen dataclass with read-only arrays, every frame id resolved and every advertised tip's chain
built at construction (another frame's chain is built once, under a lock, on first use), and a
``pin.Model`` that nothing writes.

What Pinocchio writes, a ``pin.Data``, is per thread (:meth:`RobotModel.thread_data`, created on a
thread's first kinematics call). No function leaves state in it for a later call: each fills it
from the values it is given and copies out what it returns. So two calls can only collide when they
run at once, on two threads, and then they write two ``Data``. Chosen over a workspace argument
because the common calls stay as they are and as cheap (``robot.fk(values, tip)``: one thread-local
read, no allocation) and no caller can hand its scratch to another thread; the threads are few and
long-lived, and a thread's ``Data`` goes with it. Compiled callers (the solver kernel, the tick)
take writable copies of the arrays they pass in (:meth:`Chain.copy`).
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pinocchio as pin

from ik_service.errors import FrameNotFound, InvalidModel, JointNotFound
from ik_service.models.chain import PRISMATIC, Chain, build_chain, read_only
from ik_service.models.reduce import JointInfo, reduce_model
from ik_service.models.values import (
    DEFAULT_MEASURED_TOLERANCE,
    MAX_UNBOUNDED_VALUE,
    check_values,
    values_from_named,
)

TWO_PI = math.tau

_TARGETABLE = (pin.FrameType.BODY, pin.FrameType.OP_FRAME, pin.FrameType.FIXED_JOINT)
"""Frame types a tip may be, in order of preference when a name is used by several frames."""


class _ThreadData(threading.local):
    """One ``pin.Data`` per thread, created on the thread's first access."""

    def __init__(self, model: pin.Model) -> None:
        self.data = model.createData()


@dataclass(frozen=True, eq=False)
class RobotModel:
    """A model the service can solve on, immutable and safe to share between threads.

    Build it with :meth:`from_pinocchio`; models are usually obtained from a
    :class:`~ik_service.models.registry.Registry`. See the module docstring for what may be shared
    and how the kinematics calls stay apart.

    Attributes:
        id: the id the model is served under.
        model: the reduced Pinocchio model (shared, read-only: nothing writes it).
        joints: the movable joints, in value order.
        tips: the advertised tip frames, default first.
        source: where the model came from.
        description: one line for listings.
        urdf: the URDF text a registered model was built from (traces draw it; empty for a
            preset, whose file ships with example-robot-data).
        measured_tolerance: how far outside a limit a given joint value (a seed, FK input or
            measured state) may lie and still be accepted, clamped onto the limit [rad] or [m].
        lower, upper: (n,) joint limits [rad] or [m], ``+-inf`` where unbounded (read-only).
        velocity: (n,) velocity limits [rad/s] or [m/s] (read-only).
        acceleration: (n,) acceleration limits [rad/s^2] or [m/s^2], NaN where unknown
            (read-only).
        full_turn: (n,) True for a revolute joint whose range spans a full turn (a value may be
            shifted by 2 pi and stay within limits) (read-only).

    """

    id: str
    model: pin.Model
    joints: tuple[JointInfo, ...]
    tips: tuple[str, ...]
    source: str
    description: str = ""
    measured_tolerance: float = DEFAULT_MEASURED_TOLERANCE
    urdf: str = field(default="", repr=False)
    lower: np.ndarray = field(init=False, repr=False)
    upper: np.ndarray = field(init=False, repr=False)
    velocity: np.ndarray = field(init=False, repr=False)
    acceleration: np.ndarray = field(init=False, repr=False)
    full_turn: np.ndarray = field(init=False, repr=False)
    _frame_ids: dict[str, int] = field(init=False, repr=False)  # never written after __init__
    _frame_names: tuple[str, ...] = field(init=False, repr=False)
    _chains: dict[str, Chain] = field(init=False, repr=False)
    _chain_lock: threading.Lock = field(init=False, repr=False)
    _thread: _ThreadData = field(init=False, repr=False)
    _continuous: bool = field(init=False, repr=False)
    index_of: dict[str, int] = field(init=False, repr=False)  # never written after __init__
    accept_lower: np.ndarray = field(init=False, repr=False)
    """(n,) lowest accepted given value: ``lower - measured_tolerance``, at least -1e6."""
    accept_upper: np.ndarray = field(init=False, repr=False)
    """(n,) highest accepted given value: ``upper + measured_tolerance``, at most 1e6."""

    def __post_init__(self) -> None:
        init = object.__setattr__  # a frozen dataclass sets its derived fields once, here
        init(self, "joints", tuple(self.joints))
        init(self, "tips", tuple(self.tips))
        joints = self.joints
        init(self, "_continuous", any(j.type == "continuous" for j in joints))
        init(self, "index_of", {j.name: j.index for j in joints})
        lower = np.array([j.lower for j in joints], dtype=float)
        upper = np.array([j.upper for j in joints], dtype=float)
        init(self, "lower", read_only(lower))
        init(self, "upper", read_only(upper))
        init(self, "velocity", read_only(np.array([j.velocity for j in joints], dtype=float)))
        init(self, "acceleration", read_only(np.array([j.acceleration for j in joints], float)))
        tol = self.measured_tolerance
        init(self, "accept_lower", read_only(np.maximum(lower - tol, -MAX_UNBOUNDED_VALUE)))
        init(self, "accept_upper", read_only(np.minimum(upper + tol, MAX_UNBOUNDED_VALUE)))
        full_turn = [j.type != "prismatic" and j.upper - j.lower >= TWO_PI - 1e-9 for j in joints]
        init(self, "full_turn", read_only(np.array(full_turn, dtype=np.bool_)))
        ids: dict[str, int] = {}
        for ftype in _TARGETABLE:  # the first frame of the preferred type, as getFrameId
            for fid, frame in enumerate(self.model.frames):
                if frame.type == ftype:
                    ids.setdefault(frame.name, fid)
        names = dict.fromkeys(f.name for f in self.model.frames if f.type in _TARGETABLE)
        init(self, "_frame_ids", ids)
        init(self, "_frame_names", tuple(names))
        init(self, "_chain_lock", threading.Lock())
        init(self, "_thread", _ThreadData(self.model))
        turns = self.full_turn
        chains = {t: build_chain(self.model, joints, turns, t, self.frame_id(t)) for t in self.tips}
        init(self, "_chains", chains)

    # -- construction ----------------------------------------------------------------------------

    @classmethod
    def from_pinocchio(
        cls,
        model_id: str,
        full: pin.Model,
        *,
        tips: tuple[str, ...] | list[str],
        keep: tuple[str, ...] | list[str] | None = None,
        lock: tuple[str, ...] | list[str] | None = None,
        source: str = "",
        description: str = "",
        acceleration: dict[str, float] | None = None,
        measured_tolerance: float = DEFAULT_MEASURED_TOLERANCE,
        urdf: str = "",
    ) -> RobotModel:
        """Reduce a full Pinocchio model to its movable chain and wrap it.

        Args:
            model_id: id under which the model is served.
            full: the model built from the URDF.
            tips: frames that may be targeted, default tip first.
            keep: joints to keep movable (every other joint is locked); exclusive with ``lock``.
            lock: joints to lock (every other joint stays movable).
            source: where the model came from (for descriptions).
            description: one line for listings.
            acceleration: acceleration limits by joint name [rad/s^2] or [m/s^2] (URDF has none;
                presets give the manufacturer's).
            measured_tolerance: see the attribute of that name [rad] or [m].
            urdf: the URDF text, for a model built from text (see the attribute).

        Raises:
            JointNotFound: if ``keep`` or ``lock`` names a joint the model does not have.
            FrameNotFound: if a tip is not a frame of the model.
            InvalidModel: if no tip is given, or a remaining joint is not 1-DoF.

        """
        if not tips:
            raise InvalidModel("a model needs at least one tip frame")
        model, joints = reduce_model(full, keep=keep, lock=lock, acceleration=acceleration)
        return cls(
            model_id, model, joints, tuple(tips), source, description, measured_tolerance, urdf
        )

    # -- names and sizes -------------------------------------------------------------------------

    @property
    def n(self) -> int:
        """Number of joint values (degrees of freedom)."""
        return len(self.joints)

    @property
    def nq(self) -> int:
        """Size of Pinocchio's configuration vector."""
        return int(self.model.nq)

    @property
    def nv(self) -> int:
        """Size of Pinocchio's tangent vector (equals :attr:`n`)."""
        return int(self.model.nv)

    @property
    def joint_names(self) -> list[str]:
        """Joint names in value order."""
        return [j.name for j in self.joints]

    @property
    def default_tip(self) -> str:
        """The tip used when a request names none."""
        return self.tips[0]

    @property
    def frames(self) -> list[str]:
        """Names of the model's body and fixed frames (operational-frame candidates)."""
        return list(self._frame_names)

    def frame_id(self, name: str) -> int:
        """Pinocchio id of a frame, preferring the BODY frame when a name is used twice.

        Raises:
            FrameNotFound: if the model has no such frame.

        """
        try:
            fid = self._frame_ids.get(name)
        except TypeError:  # not hashable: not a frame name either
            fid = None
        if fid is None:
            raise FrameNotFound(str(name), self.frames)
        return fid

    def check_tip(self, tip: str | None) -> str:
        """Return ``tip`` (or the default tip) after checking that it is a frame of the model.

        Any frame of the model may be targeted; :attr:`tips` are the advertised ones.
        """
        if tip is None:
            return self.default_tip
        self.frame_id(tip)
        return tip

    def joint_index(self, name: str) -> int:
        """Index of a joint in the value vector.

        Raises:
            JointNotFound: if the model has no such movable joint.

        """
        index = self.index_of.get(name)
        if index is None:
            raise JointNotFound(str(name), self.joint_names)
        return index

    # -- configurations --------------------------------------------------------------------------

    def to_q(self, values: np.ndarray) -> np.ndarray:
        """Joint values -> Pinocchio configuration."""
        if not self._continuous:
            return np.array(values, dtype=float)
        q = np.empty(self.nq)
        for j in self.joints:
            v = values[j.index]
            if j.type == "continuous":
                q[j.idx_q] = math.cos(v)
                q[j.idx_q + 1] = math.sin(v)
            else:
                q[j.idx_q] = v
        return q

    def to_values(self, q: np.ndarray) -> np.ndarray:
        """Pinocchio configuration -> joint values (continuous joints in ``(-pi, pi]``)."""
        if not self._continuous:
            return np.array(q, dtype=float)
        values = np.empty(self.n)
        for j in self.joints:
            if j.type == "continuous":
                values[j.index] = math.atan2(q[j.idx_q + 1], q[j.idx_q])
            else:
                values[j.index] = q[j.idx_q]
        return values

    def mid_values(self) -> np.ndarray:
        """The mid-limit nominal configuration (0 for unbounded joints)."""
        lo = np.where(np.isfinite(self.lower), self.lower, 0.0)
        hi = np.where(np.isfinite(self.upper), self.upper, 0.0)
        return 0.5 * (lo + hi)

    def random_values(self, rng: np.random.Generator) -> np.ndarray:
        """A uniformly random configuration within limits (``[-pi, pi]`` where unbounded)."""
        lo = np.where(np.isfinite(self.lower), self.lower, -math.pi)
        hi = np.where(np.isfinite(self.upper), self.upper, math.pi)
        return rng.uniform(lo, hi)

    def within_limits(self, values: np.ndarray, tol: float = 1e-9) -> bool:
        """True when every value lies within its limits (with a tolerance)."""
        return bool(np.all(values >= self.lower - tol) and np.all(values <= self.upper + tol))

    def check_values(self, values: Any, what: str = "seed") -> np.ndarray:
        """Validate a joint-value vector and return it as floats, clamped into the limits.

        A value at most :attr:`measured_tolerance` outside a limit (an encoder at its limit) is
        clamped onto it; see :func:`ik_service.models.values.check_values`.

        Raises:
            InvalidSeed: if it has the wrong size, is not finite, or lies farther outside the
                limits than the tolerance.
        """
        return check_values(self, values, what)

    def values_from_named(self, names: list[str], positions: list[float], what: str) -> np.ndarray:
        """Joint values from a JointState-like (names, positions) pair, in model order.

        Every movable joint must be named exactly once; names of locked joints are rejected.
        The values are checked (and clamped) as by :meth:`check_values`.

        Raises:
            InvalidSeed: on a size mismatch, a duplicate, a missing joint or a bad value.
            JointNotFound: on a name that is not a movable joint of the model.

        """
        return values_from_named(self, names, positions, what)

    # -- kinematics ------------------------------------------------------------------------------

    def thread_data(self) -> pin.Data:
        """The calling thread's own ``pin.Data`` of this model (created on first use).

        Scratch for one call at a time: fill it and read it within one function, and never hand
        it to another thread (see the module docstring).
        """
        return self._thread.data

    def fk(self, values: np.ndarray, tip: str | None = None) -> pin.SE3:
        """World pose of a tip frame at the given joint values (a new ``SE3``)."""
        fid = self.frame_id(self.tips[0] if tip is None else tip)
        q = np.asarray(values, dtype=float)  # Pinocchio only reads it
        if self._continuous:
            q = self.to_q(q)
        data = self._thread.data
        pin.forwardKinematics(self.model, data, q)
        return pin.updateFramePlacement(self.model, data, fid).copy()

    def chain(self, tip: str | None = None) -> Chain:
        """The flat kinematic chain to a tip (read-only; built once per tip and shared)."""
        tip = self.check_tip(tip)
        cached = self._chains.get(tip)
        if cached is not None:
            return cached
        with self._chain_lock:  # a frame that is not an advertised tip: built on first use
            cached = self._chains.get(tip)
            if cached is None:
                fid = self.frame_id(tip)
                cached = build_chain(self.model, self.joints, self.full_turn, tip, fid)
                self._chains[tip] = cached
            return cached

    def reach(self, tip: str | None = None) -> float:
        """An upper bound of the distance from the world origin to the tip [m].

        The sum, along the chain, of every joint placement's translation, the tip placement's,
        and each prismatic joint's largest travel: no configuration puts the tip farther away.
        """
        chain = self.chain(tip)
        r = float(np.linalg.norm(chain.placement[:, :3, 3], axis=1).sum())
        r += float(np.linalg.norm(chain.tip_placement[:3, 3]))
        for k in np.flatnonzero(chain.kind == PRISMATIC):
            lo, hi = chain.lower[k], chain.upper[k]
            bounded = math.isfinite(lo) and math.isfinite(hi)
            r += max(abs(lo), abs(hi)) if bounded else MAX_UNBOUNDED_VALUE
        return r

    def check_kinematics(self, samples: int = 16) -> None:
        """Check that every tip's pose is finite and its chain well formed, or refuse the model.

        Run on models built from user URDFs (after the text checks), at the mid-limit
        configuration and at ``samples`` random ones (fixed rng seed, so it is deterministic).

        Raises:
            InvalidModel: naming the tip whose pose is not finite or whose chain has a degenerate
                axis.
        """
        rng = np.random.default_rng(0)
        configs = [self.mid_values(), *(self.random_values(rng) for _ in range(samples))]
        for tip in self.tips:
            chain = self.chain(tip)
            if not np.all(np.isfinite(chain.axis)) or not np.all(np.isfinite(chain.placement)):
                raise InvalidModel(f"the chain to tip '{tip}' has a degenerate joint axis")
            for values in configs:
                pose = self.fk(values, tip)
                M = pose.homogeneous
                if not np.all(np.isfinite(M)) or np.abs(M[:3, 3]).max() > 1e6:
                    raise InvalidModel(
                        f"the pose of tip '{tip}' is not finite (or over 1e6 m) at joint values "
                        f"{np.round(values, 4).tolist()}: check the URDF's origins and axes"
                    )

    # -- description -----------------------------------------------------------------------------

    def describe(self) -> dict[str, Any]:
        """Plain-data description (joint names and types, limits, frames, tips, nq and nv).

        Unbounded limits are reported as ``None``.
        """

        def lim(x: float) -> float | None:
            return x if math.isfinite(x) else None

        return {
            "model": self.id,
            "description": self.description,
            "source": self.source,
            "joints": [
                {
                    "name": j.name,
                    "type": j.type,
                    "lower": lim(j.lower),
                    "upper": lim(j.upper),
                    "velocity": j.velocity,
                    "acceleration": lim(j.acceleration),
                }
                for j in self.joints
            ],
            "tips": list(self.tips),
            "default_tip": self.default_tip,
            "frames": self.frames,
            "nq": self.nq,
            "nv": self.nv,
        }

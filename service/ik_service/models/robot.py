"""A robot model ready for IK: a reduced Pinocchio model, its joints, limits and tips.

The API speaks *joint values*: one number per degree of freedom (radians or metres), in the order
of :attr:`RobotModel.joint_names`. Pinocchio's configuration ``q`` differs for continuous joints
(``nq = 2``: cos and sin); :meth:`RobotModel.to_q` and :meth:`RobotModel.to_values` convert.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pinocchio as pin

from ik_service.errors import FrameNotFound, InvalidModel, InvalidSeed, JointNotFound

REVOLUTE, PRISMATIC = 0, 1
"""Joint kind codes of a :class:`Chain` (continuous joints are revolute without limits)."""

_UNBOUNDED = 1e10
TWO_PI = math.tau

MAX_UNBOUNDED_VALUE = 1e6
"""Largest magnitude accepted for the value of a joint without limits (a continuous joint) [rad]
or [m]: multi-turn encoder readings fit, and nothing near overflow reaches the math."""


@dataclass(frozen=True)
class JointInfo:
    """One movable joint of a model.

    Attributes:
        name: joint name as in the URDF.
        type: ``revolute``, ``continuous`` or ``prismatic``.
        lower: lower position limit [rad] or [m]; ``-inf`` for a continuous joint.
        upper: upper position limit [rad] or [m]; ``+inf`` for a continuous joint.
        velocity: velocity limit [rad/s] or [m/s].
        index: position of the joint's value in the joint-value vector (``idx_v``).
        idx_q: first index of the joint in Pinocchio's configuration vector.
        pin_id: Pinocchio joint id.
        acceleration: acceleration limit [rad/s^2] or [m/s^2]; NaN when the model does not know
            it (URDF has no such field).

    """

    name: str
    type: str
    lower: float
    upper: float
    velocity: float
    index: int
    idx_q: int
    pin_id: int
    acceleration: float = math.nan


@dataclass(frozen=True)
class Chain:
    """The kinematic path from the world to one tip frame, as flat arrays for the fast solver.

    The tip pose is ``prod_k (M[k] @ exp(S[k] * x[k])) @ tip``, with ``x[k] = values[index[k]]``.

    Attributes:
        tip: tip frame name.
        placement: (n, 4, 4) joint placements relative to the parent joint.
        axis: (n, 3) unit joint axes in the joint frame.
        kind: (n,) :data:`REVOLUTE` or :data:`PRISMATIC`.
        index: (n,) index of each chain joint in the joint-value vector.
        tip_placement: (4, 4) tip frame relative to the last joint.
        lower, upper: (n,) limits of the chain joints (``+-inf`` when unbounded).
        wrap: (n,) True where a revolute joint's range spans a full turn, so a value may be shifted
            by 2 pi to re-enter the limits.

    """

    tip: str
    placement: np.ndarray
    axis: np.ndarray
    kind: np.ndarray
    index: np.ndarray
    tip_placement: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    wrap: np.ndarray


def _joint_type(jmodel: Any) -> str:
    short = jmodel.shortname()
    if jmodel.nv != 1:
        return short
    if jmodel.nq == 2:
        return "continuous"
    if "Prismatic" in short or short.startswith("JointModelP"):
        return "prismatic"
    if "Revolute" in short or short.startswith("JointModelR"):
        return "revolute"
    return short


def _rename_colliding_joints(full: pin.Model, joint_ids: list[int]) -> pin.Model:
    """Rename locked joints whose name is also a body frame's (e.g. so100's ``gripper``).

    Reduction turns a locked joint into a fixed frame of the same name, which would make the body
    frame's name ambiguous. The locked joint (never visible through the API) gets a suffix.
    """
    body_names = {f.name for f in full.frames if f.type != pin.FrameType.JOINT}
    colliding = [j for j in joint_ids if full.names[j] in body_names]
    if not colliding:
        return full
    full = full.copy()
    for jid in colliding:
        old = full.names[jid]
        for i, frame in enumerate(full.frames):
            if frame.name == old and frame.type == pin.FrameType.JOINT:
                frame.name = f"{old}__locked"
                full.frames[i] = frame
        full.names[jid] = f"{old}__locked"
    return full


@dataclass
class RobotModel:
    """A model the service can solve on (see module docstring).

    Build it with :meth:`from_pinocchio`; models are usually obtained from a
    :class:`~ik_service.models.registry.Registry`.
    """

    id: str
    model: pin.Model
    joints: tuple[JointInfo, ...]
    tips: tuple[str, ...]
    source: str
    description: str = ""
    data: pin.Data = field(init=False, repr=False)
    lower: np.ndarray = field(init=False, repr=False)
    upper: np.ndarray = field(init=False, repr=False)
    velocity: np.ndarray = field(init=False, repr=False)
    acceleration: np.ndarray = field(init=False, repr=False)
    """Per joint: acceleration limit [rad/s^2] or [m/s^2], NaN where unknown."""
    full_turn: np.ndarray = field(init=False, repr=False)
    """Per joint: a revolute joint whose range spans a full turn (a value may be shifted by 2 pi
    and stay within limits)."""
    _chains: dict[str, Chain] = field(init=False, repr=False, default_factory=dict)
    _frame_ids: dict[str, int] = field(init=False, repr=False, default_factory=dict)
    _continuous: bool = field(init=False, repr=False, default=False)
    _index_of: dict[str, int] = field(init=False, repr=False, default_factory=dict)
    _lower_tol: np.ndarray = field(init=False, repr=False)
    _upper_tol: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        self.data = self.model.createData()
        self._continuous = any(j.type == "continuous" for j in self.joints)
        self._index_of = {j.name: j.index for j in self.joints}
        self.lower = np.array([j.lower for j in self.joints])
        self.upper = np.array([j.upper for j in self.joints])
        self.velocity = np.array([j.velocity for j in self.joints])
        self.acceleration = np.array([j.acceleration for j in self.joints])
        self._lower_tol = np.maximum(self.lower - 1e-9, -MAX_UNBOUNDED_VALUE)
        self._upper_tol = np.minimum(self.upper + 1e-9, MAX_UNBOUNDED_VALUE)
        self.full_turn = np.array(
            [j.type != "prismatic" and j.upper - j.lower >= TWO_PI - 1e-9 for j in self.joints]
        )
        for tip in self.tips:
            self.frame_id(tip)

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

        Raises:
            JointNotFound: if ``keep`` or ``lock`` names a joint the model does not have.
            FrameNotFound: if a tip is not a frame of the model.
            InvalidModel: if no tip is given, or a remaining joint is not 1-DoF.

        """
        if not tips:
            raise InvalidModel("a model needs at least one tip frame")
        names = [full.names[j] for j in range(1, full.njoints)]
        for name in list(keep or ()) + list(lock or ()):
            if name not in names:
                raise JointNotFound(name, names)
        if keep is not None:
            locked = [n for n in names if n not in keep]
        else:
            locked = list(lock or ())
        q_ref = pin.neutral(full)
        q_ref = np.clip(q_ref, full.lowerPositionLimit, full.upperPositionLimit)
        lock_ids = [full.getJointId(n) for n in locked]
        full = _rename_colliding_joints(full, lock_ids)
        model = pin.buildReducedModel(full, lock_ids, q_ref) if lock_ids else full.copy()
        joints = []
        for j in range(1, model.njoints):
            jm = model.joints[j]
            kind = _joint_type(jm)
            if kind not in ("revolute", "continuous", "prismatic"):
                raise InvalidModel(
                    f"joint '{model.names[j]}' is of type {kind}; only revolute, continuous and "
                    "prismatic joints can be solved: lock it"
                )
            lo = float(model.lowerPositionLimit[jm.idx_q])
            hi = float(model.upperPositionLimit[jm.idx_q])
            if kind == "continuous" or lo <= -_UNBOUNDED:
                lo = -math.inf
            if kind == "continuous" or hi >= _UNBOUNDED:
                hi = math.inf
            if lo > hi:
                raise InvalidModel(f"joint '{model.names[j]}' has lower limit {lo} > upper {hi}")
            vel = float(model.velocityLimit[jm.idx_v])
            acc = float((acceleration or {}).get(model.names[j], math.nan))
            joints.append(
                JointInfo(model.names[j], kind, lo, hi, vel, jm.idx_v, jm.idx_q, j, acc),
            )
        if not joints:
            raise InvalidModel("no movable joint is left after locking")
        return cls(model_id, model, tuple(joints), tuple(tips), source, description)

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
        seen: dict[str, None] = {}
        for f in self.model.frames:
            if f.type in (pin.FrameType.BODY, pin.FrameType.OP_FRAME, pin.FrameType.FIXED_JOINT):
                seen.setdefault(f.name, None)
        return list(seen)

    def frame_id(self, name: str) -> int:
        """Pinocchio id of a frame, preferring the BODY frame when a name is used twice.

        Raises:
            FrameNotFound: if the model has no such frame.

        """
        fid = self._frame_ids.get(name)
        if fid is not None:
            return fid
        if isinstance(name, str):
            for ftype in (pin.FrameType.BODY, pin.FrameType.OP_FRAME, pin.FrameType.FIXED_JOINT):
                if self.model.existFrame(name, ftype):
                    fid = int(self.model.getFrameId(name, ftype))
                    self._frame_ids[name] = fid
                    return fid
        raise FrameNotFound(str(name), self.frames)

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
        index = self._index_of.get(name)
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
        """Validate a joint-value vector and return it as floats.

        Raises:
            InvalidSeed: if it has the wrong size, is not finite, or lies outside the limits.
        """
        try:
            arr = np.array(values, dtype=float).reshape(-1)
        except (TypeError, ValueError) as exc:
            raise InvalidSeed(f"{what} must be a list of {self.n} numbers") from exc
        if arr.shape != (self.n,):
            raise InvalidSeed(
                f"{what} has {arr.size} values; model '{self.id}' has {self.n} joints: "
                f"{self.joint_names}"
            )
        # One vectorised test for the common case (comparisons with NaN are False).
        if bool(np.all((arr >= self._lower_tol) & (arr <= self._upper_tol))):
            return arr
        if not np.all(np.isfinite(arr)):
            bad = [self.joint_names[i] for i in np.flatnonzero(~np.isfinite(arr))]
            raise InvalidSeed(f"{what} is not finite for joints {bad}")
        huge = np.flatnonzero(np.abs(arr) > MAX_UNBOUNDED_VALUE)
        if huge.size:
            j = self.joints[int(huge[0])]
            raise InvalidSeed(
                f"{what} value {arr[huge[0]]:.6g} of joint '{j.name}' is out of range; "
                f"values of joints without limits must be within +-{MAX_UNBOUNDED_VALUE:g}"
            )
        i = int(np.flatnonzero((arr < self._lower_tol) | (arr > self._upper_tol))[0])
        j = self.joints[i]
        raise InvalidSeed(
            f"{what} value {arr[i]:.6g} of joint '{j.name}' is outside its limits "
            f"[{j.lower:.6g}, {j.upper:.6g}]"
        )

    def values_from_named(self, names: list[str], positions: list[float], what: str) -> np.ndarray:
        """Joint values from a JointState-like (names, positions) pair, in model order.

        Every movable joint must be named exactly once; names of locked joints are rejected.

        Raises:
            InvalidSeed: on a size mismatch, a duplicate, or a missing joint.
            JointNotFound: on a name that is not a movable joint of the model.

        """
        if len(names) != len(positions):
            raise InvalidSeed(f"{what}: {len(names)} names but {len(positions)} positions")
        if len(names) != self.n or set(names) != self._index_of.keys():
            if len(set(names)) != len(names):
                raise InvalidSeed(f"{what}: duplicate joint names in {names}")
            for name in names:
                self.joint_index(name)
            missing = [n for n in self.joint_names if n not in set(names)]
            raise InvalidSeed(f"{what}: missing joints {missing}")
        values = np.empty(self.n)
        try:
            for name, pos in zip(names, positions, strict=True):
                values[self._index_of[name]] = pos
        except (TypeError, ValueError) as exc:
            raise InvalidSeed(f"{what}: positions must be numbers") from exc
        return self.check_values(values, what)

    # -- kinematics ------------------------------------------------------------------------------

    def fk(self, values: np.ndarray, tip: str | None = None) -> pin.SE3:
        """World pose of a tip frame at the given joint values."""
        fid = self.frame_id(self.default_tip if tip is None else tip)
        q = self.to_q(np.asarray(values, dtype=float))
        pin.forwardKinematics(self.model, self.data, q)
        return pin.updateFramePlacement(self.model, self.data, fid).copy()

    def chain(self, tip: str | None = None) -> Chain:
        """The flat kinematic chain to a tip (cached)."""
        tip = self.check_tip(tip)
        cached = self._chains.get(tip)
        if cached is not None:
            return cached
        fid = self.frame_id(tip)
        frame = self.model.frames[fid]
        path = [j for j in self.model.supports[frame.parentJoint] if j > 0]
        by_pin = {j.pin_id: j for j in self.joints}
        data = self.model.createData()
        pin.forwardKinematics(self.model, data, pin.neutral(self.model))
        placement, axis, kind, index, lower, upper, wrap = [], [], [], [], [], [], []
        for jid in path:
            info = by_pin[jid]
            motion = np.asarray(data.joints[jid].S).reshape(6, -1)[:, 0]
            lin, ang = motion[:3], motion[3:]
            if info.type == "prismatic":
                kind.append(PRISMATIC)
                axis.append(lin / np.linalg.norm(lin))
            else:
                kind.append(REVOLUTE)
                axis.append(ang / np.linalg.norm(ang))
            placement.append(self.model.jointPlacements[jid].homogeneous)
            index.append(info.index)
            lower.append(info.lower)
            upper.append(info.upper)
            wrap.append(bool(self.full_turn[info.index]))
        chain = Chain(
            tip=tip,
            placement=np.ascontiguousarray(np.array(placement).reshape(-1, 4, 4)),
            axis=np.ascontiguousarray(np.array(axis).reshape(-1, 3)),
            kind=np.array(kind, dtype=np.int64),
            index=np.array(index, dtype=np.int64),
            tip_placement=np.ascontiguousarray(frame.placement.homogeneous),
            lower=np.array(lower, dtype=float),
            upper=np.array(upper, dtype=float),
            wrap=np.array(wrap, dtype=np.bool_),
        )
        self._chains[tip] = chain
        return chain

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

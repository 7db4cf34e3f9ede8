"""Parameters of a streaming differential-IK session (validated, with defaults)."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, Literal

from ik_service.errors import InvalidOptions

SolverName = Literal["dls", "qp"]

MIN_RATE_HZ = 50.0
MAX_RATE_HZ = 1000.0


@dataclass(frozen=True)
class SessionParams:
    """Parameters of one session.

    Attributes:
        tip: tip frame to steer (``None``: the model's default tip; resolved at open).
        rate_hz: tick rate [Hz], 50 to 1000.
        tau_position: response time of the position error [s] (gain ``1 / tau``).
        tau_orientation: response time of the orientation error [s].
        damping: DLS damping ``rho`` of ``J^T (J J^T + rho I)^-1 V`` [(m/s)^2], >= 0.
        velocity_scale: fraction of each joint's velocity limit that a reference may use, (0, 1].
        limit_margin: distance kept from each joint position limit [rad] or [m], >= 0.
        stale_timeout: a target older than this (service clock, from arrival) halts the session [s].
        halt_time: the smooth halt from the velocity limits to rest takes this long at the default
            acceleration limits [s]: the default acceleration limit of joint ``i`` is
            ``velocity_scale * v_max_i / halt_time``.
        max_acceleration: acceleration limits of the reference [rad/s^2] or [m/s^2]: one number for
            every joint, or ``{joint name: value}`` for some (the others keep the default); None
            for the default. They bound every change of velocity: at start, on resume, in halts
            and on target jumps; the model's own limits (where known) are never exceeded.
        idle_timeout: a session that receives no target for this long closes itself [s].
        liveliness_grace: time the opening client has to declare its liveliness token [s].
        solver: ``dls`` (DLS, velocity limits by uniform scaling, position limits by clamping) or
            ``qp`` (velocity-level QP with both limits as box constraints).
        exact_jacobian: include ``Jlog3`` in the rotation rows (the error then decays exactly at
            ``tau`` under ideal tracking); False uses ``J_omega`` alone.
        avoid_collisions: keep ``collision_margin`` on every active pair (self and the model's
            scene as it is when the session opens): QP slides along obstacles, DLS halts before
            them (``diffik/collisions.py``).
        collision_margin: the distance every pair keeps [m], in [0, 1].

    """

    tip: str | None = None
    rate_hz: float = 500.0
    tau_position: float = 0.05
    tau_orientation: float = 0.05
    damping: float = 1e-4
    velocity_scale: float = 1.0
    limit_margin: float = 0.01
    stale_timeout: float = 0.1
    halt_time: float = 0.2
    max_acceleration: float | dict[str, float] | None = None
    idle_timeout: float = 30.0
    liveliness_grace: float = 2.0
    solver: SolverName = "dls"
    exact_jacobian: bool = True
    avoid_collisions: bool = False
    collision_margin: float = 0.005

    def __post_init__(self) -> None:
        def number(name: str, lo: float, hi: float, lo_open: bool = False) -> None:
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise InvalidOptions(f"{name} must be a number, got {value!r}")
            ok = math.isfinite(value) and (value > lo if lo_open else value >= lo) and value <= hi
            if not ok:
                left = "(" if lo_open else "["
                raise InvalidOptions(f"{name} must be in {left}{lo:g}, {hi:g}], got {value!r}")

        number("rate_hz", MIN_RATE_HZ, MAX_RATE_HZ)
        number("tau_position", 0.001, 100.0)
        number("tau_orientation", 0.001, 100.0)
        number("damping", 0.0, 1.0)
        number("velocity_scale", 0.0, 1.0, lo_open=True)
        number("limit_margin", 0.0, 1.0)
        number("stale_timeout", 0.001, 60.0)
        number("halt_time", 0.001, 10.0)
        _check_acceleration(self.max_acceleration)
        number("idle_timeout", 0.1, 86400.0)
        number("liveliness_grace", 0.1, 60.0)
        if self.solver not in ("dls", "qp"):
            raise InvalidOptions(f"solver must be one of ['dls', 'qp'], got {self.solver!r}")
        if not isinstance(self.exact_jacobian, bool):
            raise InvalidOptions(
                f"exact_jacobian must be true or false, got {self.exact_jacobian!r}"
            )
        if not isinstance(self.avoid_collisions, bool):
            raise InvalidOptions(
                f"avoid_collisions must be true or false, got {self.avoid_collisions!r}"
            )
        number("collision_margin", 0.0, 1.0)
        if self.tip is not None and not isinstance(self.tip, str):
            raise InvalidOptions(f"tip must be a frame name, got {self.tip!r}")

    @property
    def dt(self) -> float:
        """Tick period [s]."""
        return 1.0 / self.rate_hz

    @classmethod
    def names(cls) -> list[str]:
        """Names of all parameters."""
        return [f.name for f in dataclasses.fields(cls)]

    @classmethod
    def from_dict(cls, values: dict[str, Any], base: SessionParams | None = None) -> SessionParams:
        """Parameters from a plain dict (wire form), on top of ``base`` (or the defaults).

        The wire form may give ``tau`` as a number (both time constants) or as
        ``{"position": s, "orientation": s}``.

        Raises:
            InvalidOptions: on an unknown name or a value out of range.

        """
        values = dict(values)
        tau = values.pop("tau", None)
        if tau is not None:
            if isinstance(tau, dict):
                extra = sorted(set(tau) - {"position", "orientation"})
                if extra:
                    raise InvalidOptions(
                        f"tau has unknown keys {extra}; valid: position, orientation"
                    )
                if "position" in tau:
                    values["tau_position"] = tau["position"]
                if "orientation" in tau:
                    values["tau_orientation"] = tau["orientation"]
            else:
                values["tau_position"] = tau
                values["tau_orientation"] = tau
        valid = cls.names()
        unknown = sorted(set(values) - set(valid))
        if unknown:
            raise InvalidOptions(f"unknown session parameters {unknown}; valid: {[*valid, 'tau']}")
        return dataclasses.replace(base or cls(), **values)

    def to_dict(self) -> dict[str, Any]:
        """Plain-dict (wire) form, with ``tau`` as ``{"position", "orientation"}``."""
        out = dataclasses.asdict(self)
        out["tau"] = {
            "position": out.pop("tau_position"),
            "orientation": out.pop("tau_orientation"),
        }
        return out


def _check_acceleration(value: Any) -> None:
    """``max_acceleration``: None, a number in (0, 1e4], or a map of joint names to such numbers."""
    items = value.items() if isinstance(value, dict) else [("max_acceleration", value)]
    if value is None:
        return
    if isinstance(value, dict) and not 0 < len(value) <= 256:
        raise InvalidOptions("max_acceleration as a map needs 1 to 256 joint names")
    for name, v in items:
        ok = isinstance(v, int | float) and not isinstance(v, bool)
        if not (ok and math.isfinite(v) and 0 < v <= 1e4) or not isinstance(name, str):
            raise InvalidOptions(
                f"max_acceleration must be a number in (0, 10000] [rad/s^2 or m/s^2] or a map of "
                f"joint names to such numbers; got {name}: {v!r}"
            )

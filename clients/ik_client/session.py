"""Client side of streaming differential-IK sessions.

::

    import zenoh
    from ik_client.session import open_session

    with zenoh.open(conf) as z, open_session(z, "panda", rate_hz=500, tau=0.05) as s:
        s.send_state(names, measured)  # the robot's joints: the first reference is these
        s.wait_ready()
        s.send_target({"position": [0.5, 0.0, 0.4], "orientation": [0, 1, 0, 0]})
        for ref in s.refs(timeout=1.0, max_count=100):
            print(ref["position"], ref["pos_err"])

A session opened without ``initial`` publishes no reference until the robot's measured joints
arrive on its ``state`` stream (:meth:`Session.send_state`, or a robot driver holding the token):
state ``waiting_for_state``. With ``initial`` it starts there. The session declares the
liveliness token ``.../alive`` right after the open reply: if this process dies or closes its
zenoh session, the service halts the session smoothly and closes it.
Depends on zenoh, msgpack and the schemas only (never on the service's code).
"""

from __future__ import annotations

import collections
import threading
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from typing import Any

import msgpack
import zenoh
from ik_contract import keys

from ik_client.errors import (
    ModelNotFoundError,
    NoServiceError,
    ServiceError,
    ServiceTimeoutError,
    UnknownSessionError,
)
from ik_client.transport import ENCODING, request

Pose = Mapping[str, Sequence[float]] | tuple[Sequence[float], Sequence[float]]
"""``{"position": [x, y, z], "orientation": [qx, qy, qz, qw]}`` or ``(position, orientation)``."""
RefCallback = Callable[[dict[str, Any]], None]
WAITING = "waiting_for_state"
"""The state of a session opened without ``initial`` until the robot's measured joints arrive."""


SessionError = ServiceError
"""The service answered a session request with an error code (a typed subclass of
:class:`ik_client.errors.ServiceError`: ``UnknownSessionError``, ``SessionLimitError``,
``InvalidOptionsError``, ...; attributes ``code``, ``name``, ``message``, ``reply``)."""


def _zenoh_session(client: Any) -> zenoh.Session:
    if isinstance(client, zenoh.Session):
        return client
    for attr in ("session", "zsession", "_session", "_z"):
        z = getattr(client, attr, None)
        if isinstance(z, zenoh.Session):
            return z
    raise TypeError("open_session needs a zenoh.Session or an ik_client client holding one")


def _pose_map(pose: Pose) -> dict[str, list[float]]:
    if isinstance(pose, Mapping):
        position, orientation = pose["position"], pose["orientation"]
    else:
        position, orientation = pose
    return {
        "position": [float(v) for v in position],
        "orientation": [float(v) for v in orientation],
    }


def open_session(
    client: Any,
    model: str,
    *,
    timeout: float = 5.0,
    on_ref: RefCallback | None = None,
    queue_size: int = 10_000,
    initial: Mapping[str, Sequence[Any]] | None = None,
    **params: Any,
) -> Session:
    """Open a streaming session on ``model``.

    Args:
        client: a ``zenoh.Session`` (or an ik_client client holding one).
        model: model id, e.g. ``panda``.
        timeout: reply timeout [s].
        on_ref: optional callback for each reference (called on a zenoh thread: keep it short).
        queue_size: references buffered for :meth:`Session.refs` (oldest dropped beyond).
        initial: initial joints ``{"name": [...], "position": [...]}``; without them the
            session publishes nothing until measured joints arrive (:meth:`Session.send_state`)
            and starts exactly there.
        **params: session parameters (``tip``, ``rate_hz``, ``tau``, ``damping``,
            ``velocity_scale``, ``limit_margin``, ``stale_timeout``, ``halt_time``,
            ``idle_timeout``, ``liveliness_grace``, ``solver``, ``exact_jacobian``), and the
            stacked tasks: ``tips=[{"tip": ..., "weight": ...}]`` (further tips, given targets
            with :meth:`Session.send_target`'s ``tips``) and ``posture={"joints": {...},
            "gain": k, "weight": w}`` (a rest posture kept in the null space).

    Raises:
        ServiceError: (a typed subclass) the service refused: unknown model, bad parameter,
            session limit...
        ServiceTimeoutError: no answer within ``timeout``.

    """
    z = _zenoh_session(client)
    body: dict[str, Any] = {"v": 1, "request_id": f"open-{time.time_ns()}", **params}
    if initial is not None:
        body["initial"] = {"name": list(initial["name"]), "position": list(initial["position"])}
    reply = request(z, keys.session_query(model, "open"), body, timeout)
    return Session(z, model, reply, on_ref=on_ref, queue_size=queue_size, timeout=timeout)


def mid_limit_initial(client: Any, model: str, timeout: float = 5.0) -> dict[str, list[Any]]:
    """The mid-limit configuration from the model's info reply, as ``initial`` joints.

    For demos without a robot only: a real arm's session starts from its measured joints (open
    without ``initial`` and publish them). Joints without limits take 0. A zenoh session opened
    just now may not see the service yet: ``NoServiceError`` is retried until ``timeout`` [s].
    """
    z = _zenoh_session(client)
    deadline = time.monotonic() + timeout
    pause = threading.Event()
    for _ in range(max(1, int(timeout / 0.05))):
        try:
            info = request(z, keys.svc(model, "info"), {"v": 1}, timeout)
            break
        except NoServiceError:
            if time.monotonic() > deadline:
                raise
            pause.wait(0.05)
    else:
        info = request(z, keys.svc(model, "info"), {"v": 1}, timeout)
    names, values = [], []
    for j in info["joints"]:
        lo, hi = j["lower"], j["upper"]
        names.append(j["name"])
        values.append(0.5 * (lo + hi) if lo is not None and hi is not None else 0.0)
    return {"name": names, "position": values}


class Session:
    """An open session: send targets, receive references and status; a context manager."""

    def __init__(
        self,
        z: zenoh.Session,
        model: str,
        reply: Mapping[str, Any],
        *,
        on_ref: RefCallback | None = None,
        queue_size: int = 10_000,
        timeout: float = 5.0,
    ) -> None:
        """Attach to a session from its open reply (use :func:`open_session`)."""
        self._z = z
        self.model = model
        self.sid: str = reply["session"]
        self.token: str = reply["token"]
        """The session's ownership secret: every target, state, update and close carries it."""
        self.keys: dict[str, str] = dict(reply["keys"])
        self.params: dict[str, Any] = dict(reply.get("params") or {})
        joints = reply.get("joints") or {}
        self.joint_names: list[str] = list(joints.get("name") or [])
        self.initial: list[float] = list(joints.get("position") or [])
        self.pose: dict[str, list[float]] | None = reply.get("pose")
        """Tip pose at the initial reference (None while waiting for measured joints)."""
        self.state: str = reply.get("state", "idle")
        """The state of the open reply: ``idle`` with ``initial``, else ``waiting_for_state``."""
        self.limits: dict[str, list[float | None]] = dict(reply.get("limits") or {})
        self._timeout = timeout
        self._callbacks: list[RefCallback] = [on_ref] if on_ref is not None else []
        self._refs: collections.deque[dict[str, Any]] = collections.deque(maxlen=queue_size)
        self._cond = threading.Condition()
        self._status: dict[str, Any] | None = None
        self._status_cond = threading.Condition()
        self.last_ref: dict[str, Any] | None = None
        self._seq = 0
        self._state_seq = 0
        self._closed = False
        self._alive = z.liveliness().declare_token(self.keys["alive"])
        self._ref_sub = z.declare_subscriber(self.keys["ref"], self._on_ref)
        self._status_sub = z.declare_subscriber(self.keys["status"], self._on_status)
        self._target_pub = z.declare_publisher(
            self.keys["target"],
            encoding=ENCODING,
            congestion_control=zenoh.CongestionControl.DROP,
            priority=zenoh.Priority.REAL_TIME,
            express=True,
        )
        self._state_pub = z.declare_publisher(
            self.keys["state"],
            encoding=ENCODING,
            congestion_control=zenoh.CongestionControl.DROP,
            express=True,
        )

    # -- streams ---------------------------------------------------------------------------------

    def send_target(
        self,
        pose: Pose,
        twist: Sequence[float] | None = None,
        tips: Mapping[str, Pose] | None = None,
    ) -> int:
        """Publish a target pose (and an optional world-aligned feed-forward twist).

        Args:
            pose: ``{"position": [x, y, z], "orientation": [qx, qy, qz, qw]}`` [m] or a tuple.
            twist: ``[vx, vy, vz, wx, wy, wz]`` [m/s, rad/s].
            tips: targets of the further tips the session was opened with, ``{tip: pose}``.

        Returns:
            The message's ``seq``.

        """
        self._seq += 1
        msg: dict[str, Any] = {
            "seq": self._seq,
            "token": self.token,
            "pose": _pose_map(pose),
            "stamp_ns": time.time_ns(),
        }
        if twist is not None:
            msg["twist"] = [float(v) for v in twist]
        if tips:
            msg["tips"] = [{"tip": tip, "pose": _pose_map(p)} for tip, p in tips.items()]
        self._target_pub.put(msgpack.packb(msg))
        return self._seq

    def send_raw(self, payload: bytes | Mapping[str, Any]) -> None:
        """Publish an arbitrary target message (tests of the service's input checks).

        A map without a ``token`` gets the session's; bytes are sent as they are.
        """
        if isinstance(payload, bytes):
            data = payload
        else:
            data = msgpack.packb({"token": self.token, **payload})
        self._target_pub.put(data)

    def send_state(self, names: Sequence[str], positions: Sequence[float]) -> int:
        """Publish measured joints (a robot driver's feedback)."""
        self._state_seq += 1
        msg = {
            "seq": self._state_seq,
            "token": self.token,
            "joints": {"name": list(names), "position": [float(v) for v in positions]},
        }
        self._state_pub.put(msgpack.packb(msg))
        return self._state_seq

    def on_ref(self, callback: RefCallback) -> None:
        """Call ``callback(ref)`` for every reference (on a zenoh thread: keep it short)."""
        self._callbacks.append(callback)

    def refs(
        self, timeout: float | None = None, max_count: int | None = None
    ) -> Iterator[dict[str, Any]]:
        """Iterate over references as they arrive.

        Args:
            timeout: stop when no reference arrives for this long [s] (None: wait forever).
            max_count: stop after this many.

        """
        count = 0
        while max_count is None or count < max_count:
            with self._cond:
                if not self._refs and not self._cond.wait_for(
                    lambda: bool(self._refs) or self._closed, timeout
                ):
                    return
                if not self._refs:
                    return
                ref = self._refs.popleft()
            count += 1
            yield ref

    def drain(self) -> list[dict[str, Any]]:
        """Take every buffered reference."""
        with self._cond:
            out = list(self._refs)
            self._refs.clear()
        return out

    @property
    def status(self) -> dict[str, Any] | None:
        """The latest status message (None before the first)."""
        return self._status

    def wait_status(
        self, predicate: Callable[[dict[str, Any]], bool], timeout: float = 5.0
    ) -> dict[str, Any] | None:
        """Wait until a status message satisfies ``predicate``; None on timeout."""
        with self._status_cond:
            ok = self._status_cond.wait_for(
                lambda: self._status is not None and predicate(self._status), timeout
            )
            return self._status if ok else None

    def wait_ready(self, timeout: float = 5.0) -> dict[str, Any]:
        """Wait until the session has a reference (its measured joints arrived); the status.

        Raises:
            ServiceTimeoutError: still ``waiting_for_state`` after ``timeout`` [s] (no valid
                ``state`` message reached the service: ``status["last_error"]`` says why one
                was refused).
        """
        if self.state != WAITING:
            return self._status or {}
        status = self.wait_status(lambda m: m.get("state") != WAITING, timeout)
        if status is None:
            last = (self._status or {}).get("last_error") or "no state message arrived"
            raise ServiceTimeoutError(
                f"session {self.sid} still {WAITING} after {timeout:g} s: "
                f"publish the robot's measured joints on its state key ({last})"
            )
        self.state = status["state"]
        return status

    # -- control ---------------------------------------------------------------------------------

    def update(
        self, params: Mapping[str, Any] | None = None, action: str | None = None
    ) -> dict[str, Any]:
        """Change parameters and/or ``pause``/``resume``; returns the effective parameters."""
        body: dict[str, Any] = {
            "v": 1,
            "session": self.sid,
            "token": self.token,
            "params": dict(params or {}),
        }
        if action is not None:
            body["action"] = action
        reply = request(self._z, keys.session_query(self.model, "update"), body, self._timeout)
        self.params = dict(reply.get("params") or self.params)
        return self.params

    def pause(self) -> None:
        """Halt smoothly and hold."""
        self.update(action="pause")

    def resume(self) -> None:
        """Track fresh targets again."""
        self.update(action="resume")

    def close(self) -> None:
        """Ask the service to halt and close the session; release this side (idempotent)."""
        if self._closed:
            return
        try:
            request(
                self._z,
                keys.session_query(self.model, "close"),
                {"v": 1, "session": self.sid, "token": self.token},
                self._timeout,
            )
        except (UnknownSessionError, ModelNotFoundError):
            pass  # already closed by the service (idle timeout, model unregistered, ...)
        finally:
            self._release()

    def _release(self) -> None:
        self._closed = True
        for entity in (self._target_pub, self._state_pub, self._alive):
            try:
                entity.undeclare()
            except Exception:  # the zenoh session may be closed already
                pass
        with self._cond:
            self._cond.notify_all()

    def __enter__(self) -> Session:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
        for sub in (self._ref_sub, self._status_sub):
            try:
                sub.undeclare()
            except Exception:
                pass

    # -- zenoh callbacks -------------------------------------------------------------------------

    def _on_ref(self, sample: zenoh.Sample) -> None:
        try:
            ref = msgpack.unpackb(sample.payload.to_bytes(), raw=False)
        except Exception:
            return
        self.last_ref = ref
        for cb in self._callbacks:
            cb(ref)
        with self._cond:
            self._refs.append(ref)
            self._cond.notify_all()

    def _on_status(self, sample: zenoh.Sample) -> None:
        try:
            status = msgpack.unpackb(sample.payload.to_bytes(), raw=False)
        except Exception:
            return
        with self._status_cond:
            self._status = status
            self._status_cond.notify_all()

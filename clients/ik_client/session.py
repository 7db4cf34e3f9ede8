"""Client side of streaming differential-IK sessions.

::

    import zenoh
    from ik_client.session import open_session

    with zenoh.open(conf) as z, open_session(z, "panda", rate_hz=500, tau=0.05) as s:
        s.send_target({"position": [0.5, 0.0, 0.4], "orientation": [1, 0, 0, 0]})
        for ref in s.refs(timeout=1.0, max_count=100):
            print(ref["position"], ref["pos_err"])

The session declares the liveliness token ``.../alive`` right after the open reply: if this process
dies or closes its zenoh session, the service halts the session smoothly and closes it.
Depends on zenoh, msgpack and the schemas only (never on the service's code).
"""

from __future__ import annotations

import collections
import math
import threading
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from typing import Any

import msgpack
import zenoh
from ik_contract import keys
from ik_contract.codes import Code

from ik_client.diagnose import no_reply_error
from ik_client.errors import (
    ModelNotFoundError,
    ProtocolError,
    ServiceError,
    UnknownSessionError,
    error_for,
)

ENCODING = zenoh.Encoding("application/msgpack")
TIMEOUT = b"Timeout"
"""Payload of the error reply zenoh itself delivers when a query times out."""
Pose = Mapping[str, Sequence[float]] | tuple[Sequence[float], Sequence[float]]
"""``{"position": [x, y, z], "orientation": [qx, qy, qz, qw]}`` or ``(position, orientation)``."""
RefCallback = Callable[[dict[str, Any]], None]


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


def request(
    z: zenoh.Session, key: str, body: Mapping[str, Any], timeout: float = 5.0
) -> dict[str, Any]:
    """Send one query and return its reply map.

    Raises:
        ServiceError: (a typed subclass) unless the reply is SUCCESS.
        ServiceTimeoutError: no reply within ``timeout`` [s].
        AccessDeniedError: no reply at once although the service is alive and serves ``key``
            (how zenoh reports a query that an access control list denies).
        NoServiceError: no service is alive, or none serves ``key``.
        ProtocolError: undecodable reply, or the service rejected the bytes.

    """
    t0 = time.monotonic()
    replies = z.get(key, payload=msgpack.packb(dict(body)), encoding=ENCODING, timeout=timeout)
    for reply in replies:
        if reply.ok is None and reply.err is not None and reply.err.payload.to_bytes() == TIMEOUT:
            continue  # zenoh's own error reply when the query times out
        if reply.ok is None:
            err = reply.err
            text = err.payload.to_bytes() if err is not None else b""
            raise ProtocolError(f"{key}: the service rejected the request bytes: {text!r}")
        try:
            out: dict[str, Any] = msgpack.unpackb(reply.ok.payload.to_bytes(), raw=False)
        except Exception as exc:
            raise ProtocolError(f"{key}: undecodable reply: {exc}") from exc
        if out.get("error_code") != Code.SUCCESS:
            raise error_for(out)
        return out
    raise no_reply_error(z, key, time.monotonic() - t0, timeout)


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
        initial: initial joints ``{"name": [...], "position": [...]}``.
        **params: session parameters (``tip``, ``rate_hz``, ``tau``, ``damping``,
            ``velocity_scale``, ``limit_margin``, ``stale_timeout``, ``halt_time``,
            ``idle_timeout``, ``liveliness_grace``, ``solver``, ``exact_jacobian``).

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
        """Tip pose at the initial reference."""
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

    def send_target(self, pose: Pose, twist: Sequence[float] | None = None) -> int:
        """Publish a target pose (and an optional world-aligned feed-forward twist).

        Args:
            pose: ``{"position": [x, y, z], "orientation": [qx, qy, qz, qw]}`` [m] or a tuple.
            twist: ``[vx, vy, vz, wx, wy, wz]`` [m/s, rad/s].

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


def figure_eight(
    center: Sequence[float], size: float, period: float, t: float, ease_in: float = 0.0
) -> tuple[list[float], list[float]]:
    """Point of a figure eight in the y-z plane around ``center`` at time ``t``, and its velocity.

    With ``ease_in > 0`` the path starts from rest: it is followed at the speed factor
    ``s(t) = 3 x^2 - 2 x^3`` (``x = t / ease_in``) until ``ease_in``, then at full speed, so the
    velocity and the acceleration start at zero and stay continuous (a robot's reference has
    acceleration limits: a path that starts at speed would be a velocity step).

    Args:
        center: ``[x, y, z]`` [m].
        size: half-width [m] (the height is half of it).
        period: one eight [s].
        t: time [s].
        ease_in: duration of the smooth start [s] (0: the path starts at full speed).

    Returns:
        (position [m], linear velocity [m/s]).

    """
    if 0.0 < ease_in and t < ease_in:
        x = max(t, 0.0) / ease_in
        phase, rate = ease_in * (x**3 - 0.5 * x**4), 3 * x * x - 2 * x**3
    else:
        phase, rate = t - 0.5 * ease_in, 1.0
    w = 2.0 * math.pi / period
    c = center
    position = [
        c[0],
        c[1] + size * math.sin(w * phase),
        c[2] + 0.5 * size * math.sin(2 * w * phase),
    ]
    velocity = [
        0.0,
        rate * size * w * math.cos(w * phase),
        rate * size * w * math.cos(2 * w * phase),
    ]
    return position, velocity


def stream_figure_eight(
    session: Session,
    *,
    duration: float = 10.0,
    size: float = 0.1,
    period: float = 4.0,
    target_rate: float = 100.0,
    feed_forward: bool = True,
    report: Callable[[str], None] | None = print,
    ease_in: float = 1.0,
) -> dict[str, Any]:
    """Stream a figure eight around the initial tip position, reporting the error each second.

    The eight starts from rest and reaches full speed after ``ease_in`` seconds
    (:func:`figure_eight`).

    Returns:
        A summary: targets sent, tracking references seen, mean and max ``pos_err`` [m], the
        session's overruns, rejected messages and halts.

    """
    assert session.pose is not None, "the open reply carries the initial tip pose"
    center, quat = session.pose["position"], session.pose["orientation"]
    errors: list[float] = []
    lock = threading.Lock()

    def on_ref(ref: dict[str, Any]) -> None:
        if ref.get("state") == "tracking" and ref.get("pos_err") is not None:
            with lock:
                errors.append(ref["pos_err"])

    session.on_ref(on_ref)
    rate = float(session.params.get("rate_hz", 500.0))
    pause = threading.Event()
    t0 = time.monotonic()
    next_t, last_report, sent = t0, t0, 0
    while (now := time.monotonic()) - t0 < duration:
        position, velocity = figure_eight(center, size, period, now - t0, ease_in)
        twist = [*velocity, 0.0, 0.0, 0.0] if feed_forward else None
        session.send_target({"position": position, "orientation": quat}, twist)
        sent += 1
        if report is not None and now - last_report >= 1.0:
            last_report = now
            with lock:
                recent = errors[-int(rate) :]
            if recent:
                report(
                    f"t={now - t0:5.1f} s  pos_err mean {1e3 * sum(recent) / len(recent):6.2f} mm"
                    f"  max {1e3 * max(recent):6.2f} mm"
                )
        next_t += 1.0 / target_rate
        pause.wait(max(0.0, next_t - time.monotonic()))
    status = session.status or {}
    with lock:
        errs = list(errors)
    return {
        "session": session.sid,
        "targets_sent": sent,
        "refs_tracking": len(errs),
        "pos_err_mean_m": sum(errs) / len(errs) if errs else None,
        "pos_err_max_m": max(errs) if errs else None,
        "overruns": status.get("overruns"),
        "rejected": status.get("rejected"),
        "halts": status.get("halts"),
    }


# -- `ik stream MODEL` (the ik CLI adds these two to its parser and command table) ---------------


def add_stream_parser(subparsers: Any) -> Any:
    """Add the ``stream`` sub-command to the ``ik`` parser's subparsers."""
    s = subparsers.add_parser(
        "stream", help="stream a figure-eight target to a session and print the tracking error"
    )
    s.add_argument("model")
    s.add_argument("--rate", type=float, default=500.0, help="session tick rate [Hz]")
    s.add_argument("--tau", type=float, default=0.05, help="error time constant [s]")
    s.add_argument("--duration", type=float, default=10.0, help="[s]")
    s.add_argument("--size", type=float, default=0.1, help="half-width of the eight [m]")
    s.add_argument("--period", type=float, default=4.0, help="one eight [s]")
    s.add_argument("--target-rate", type=float, default=100.0, help="targets per second")
    s.add_argument("--tip")
    s.add_argument("--no-feed-forward", action="store_true")
    s.add_argument("--json", action="store_true", help="print the summary as JSON")
    return s


def cmd_stream(client: Any, args: Any) -> int:
    """``ik stream MODEL``: open a session, stream a figure eight, print the error, close."""
    import json

    params: dict[str, Any] = {"rate_hz": args.rate, "tau": args.tau}
    if args.tip:
        params["tip"] = args.tip
    with open_session(client, args.model, queue_size=1, **params) as s:
        print(f"session {s.sid} on {args.model} at {args.rate:g} Hz", flush=True)
        summary = stream_figure_eight(
            s,
            duration=args.duration,
            size=args.size,
            period=args.period,
            target_rate=args.target_rate,
            feed_forward=not args.no_feed_forward,
            report=lambda line: print(line, flush=True),
        )
    if args.json:
        print(json.dumps(summary))
    else:
        mean, peak = summary["pos_err_mean_m"], summary["pos_err_max_m"]
        if mean is not None:
            print(f"tracking error: mean {1e3 * mean:.2f} mm, max {1e3 * peak:.2f} mm")
        print(
            f"targets sent {summary['targets_sent']}, overruns {summary['overruns']}, "
            f"rejected {summary['rejected']}, halts {summary['halts']}"
        )
    return 0

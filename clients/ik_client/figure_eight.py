"""Figure-eight targets for a streaming session, and the ``ik stream MODEL`` command.

:func:`figure_eight` is the path (position and velocity at a time); :func:`stream_figure_eight`
streams it to an open :class:`~ik_client.session.Session` and reports the tracking error;
:func:`add_stream_parser` and :func:`cmd_stream` are the ``ik stream`` sub-command.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable, Sequence
from typing import Any

from ik_client.session import Session, mid_limit_initial, open_session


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
    from ik_client.cliutil import positive_float

    s = subparsers.add_parser(
        "stream", help="stream a figure-eight target to a session and print the tracking error"
    )
    s.add_argument("model", help="model id")
    s.add_argument("--rate", type=positive_float, default=500.0, help="session tick rate [Hz]")
    s.add_argument("--tau", type=positive_float, default=0.05, help="error time constant [s]")
    s.add_argument("--duration", type=positive_float, default=10.0, help="[s]")
    s.add_argument("--size", type=positive_float, default=0.1, help="half-width of the eight [m]")
    s.add_argument("--period", type=positive_float, default=4.0, help="one eight [s]")
    s.add_argument("--target-rate", type=positive_float, default=100.0, help="targets per second")
    s.add_argument("--tip", help="tip frame (default: the model's default tip)")
    s.add_argument("--no-feed-forward", action="store_true", help="send targets without twist")
    s.add_argument("--json", action="store_true", help="print only the summary, as one JSON line")
    return s


def cmd_stream(client: Any, args: Any) -> int:
    """``ik stream MODEL``: open a session, stream a figure eight, print the error, close.

    A demo without a robot: the session starts at the mid-limit pose, given as ``initial``.
    """
    import json

    params: dict[str, Any] = {"rate_hz": args.rate, "tau": args.tau}
    if args.tip:
        params["tip"] = args.tip
    initial = mid_limit_initial(client, args.model)  # no robot here: start mid-limit explicitly
    with open_session(client, args.model, queue_size=1, initial=initial, **params) as s:
        if not args.json:  # with --json, stdout carries the JSON summary only
            print(f"session {s.sid} on {args.model} at {args.rate:g} Hz", flush=True)
        summary = stream_figure_eight(
            s,
            duration=args.duration,
            size=args.size,
            period=args.period,
            target_rate=args.target_rate,
            feed_forward=not args.no_feed_forward,
            report=None if args.json else (lambda line: print(line, flush=True)),
        )
    if args.json:
        print(json.dumps(summary), flush=True)
    else:
        mean, peak = summary["pos_err_mean_m"], summary["pos_err_max_m"]
        if mean is not None:
            print(f"tracking error: mean {1e3 * mean:.2f} mm, max {1e3 * peak:.2f} mm")
        print(
            f"targets sent {summary['targets_sent']}, overruns {summary['overruns']}, "
            f"rejected {summary['rejected']}, halts {summary['halts']}"
        )
    return 0

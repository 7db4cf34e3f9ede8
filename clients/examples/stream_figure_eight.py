"""Stream a figure-eight target to a differential-IK session and print the tracking error.

Run against `make run` (or `python -m ik_service.wire.sessions`):

    python clients/examples/stream_figure_eight.py --model panda --duration 10

The figure eight lies in the y-z plane around the tip's initial position; each target carries the
feed-forward twist (the path's derivative), so the error stays small even at speed. The last line
printed is a JSON summary (used by the tests).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import threading
import time

import zenoh

from ik_client.session import open_session


def zenoh_config(connect: list[str]) -> zenoh.Config:
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("connect/endpoints", json.dumps(connect))
    return conf


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    ap.add_argument("--connect", action="append", default=[], help="zenoh endpoint")
    ap.add_argument("--model", default="panda")
    ap.add_argument("--rate", type=float, default=500.0, help="session tick rate [Hz]")
    ap.add_argument("--target-rate", type=float, default=100.0, help="targets per second")
    ap.add_argument("--duration", type=float, default=10.0, help="[s]")
    ap.add_argument("--size", type=float, default=0.1, help="half-width of the eight [m]")
    ap.add_argument("--period", type=float, default=4.0, help="one eight [s]")
    ap.add_argument("--tau", type=float, default=0.05, help="[s]")
    ap.add_argument("--no-feed-forward", action="store_true")
    args = ap.parse_args(argv)
    connect = args.connect or ["tcp/127.0.0.1:7447"]
    errors: list[float] = []
    lock = threading.Lock()

    def on_ref(ref: dict) -> None:
        if ref["state"] == "tracking" and ref["pos_err"] is not None:
            with lock:
                errors.append(ref["pos_err"])

    with (
        zenoh.open(zenoh_config(connect)) as z,
        open_session(
            z, args.model, rate_hz=args.rate, tau=args.tau, on_ref=on_ref, queue_size=1
        ) as s,
    ):
        assert s.pose is not None
        c = s.pose["position"]
        quat = s.pose["orientation"]
        print(f"session {s.sid} on {args.model}: eight of {args.size} m around {c}", flush=True)
        w = 2 * math.pi / args.period
        period = 1.0 / args.target_rate
        tick = threading.Event()
        t0 = time.monotonic()
        next_t = t0
        last_print = t0
        sent = 0
        while True:
            now = time.monotonic()
            t = now - t0
            if t >= args.duration:
                break
            a = args.size
            pos = [c[0], c[1] + a * math.sin(w * t), c[2] + 0.5 * a * math.sin(2 * w * t)]
            twist = None
            if not args.no_feed_forward:
                twist = [0.0, a * w * math.cos(w * t), a * w * math.cos(2 * w * t), 0.0, 0.0, 0.0]
            s.send_target({"position": pos, "orientation": quat}, twist)
            sent += 1
            if now - last_print >= 1.0:
                last_print = now
                with lock:
                    recent = errors[-int(args.rate) :]
                if recent:
                    print(
                        f"t={t:5.1f} s  pos_err mean {1e3 * sum(recent) / len(recent):6.2f} mm"
                        f"  max {1e3 * max(recent):6.2f} mm",
                        flush=True,
                    )
            next_t += period
            tick.wait(max(0.0, next_t - time.monotonic()))
        status = s.status or {}
    with lock:
        errs = list(errors)
    summary = {
        "session": s.sid,
        "targets_sent": sent,
        "refs_tracking": len(errs),
        "pos_err_mean_m": sum(errs) / len(errs) if errs else None,
        "pos_err_max_m": max(errs) if errs else None,
        "overruns": status.get("overruns"),
        "rejected": status.get("rejected"),
        "halts": status.get("halts"),
    }
    print(json.dumps(summary), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""A robot stand-in: consumes a session's joint references, publishes measured joints.

It models a position-controlled arm as a first-order servo per joint
(``q_meas += (q_ref - q_meas) * dt / T``) and publishes the measured joints on the session's
``state`` key from the start: a session opened without ``initial`` waits for them
(``waiting_for_state``) and its first reference is exactly these joints; later they
re-synchronise the reference while the session is idle. The arm starts at ``--q`` (default: the
mid-limit pose from the model's info reply).

    python clients/examples/robot_standin.py --model panda --session <sid> --token <token>

(stream_figure_eight.py prints the session id and its token: measured joints are accepted only
with the session's token). The last line is a JSON summary.
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time

import msgpack
import zenoh
from ik_contract import keys

from ik_client.session import mid_limit_initial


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
    ap.add_argument("--session", required=True, help="session id")
    ap.add_argument("--token", required=True, help="the session's token (from its open reply)")
    ap.add_argument("--rate", type=float, default=100.0, help="measured-joint rate [Hz]")
    ap.add_argument("--servo-time", type=float, default=0.02, help="servo time constant T [s]")
    ap.add_argument("--duration", type=float, default=10.0, help="stop after this long [s]")
    ap.add_argument("--q", type=float, nargs="+", help="the arm's joints at start [rad or m]")
    args = ap.parse_args(argv)
    connect = args.connect or ["tcp/127.0.0.1:7447"]
    base = keys.session_prefix(args.model, args.session)
    lock = threading.Lock()
    latest: dict = {}
    closed = threading.Event()
    count = [0]

    def on_ref(sample: zenoh.Sample) -> None:
        ref = msgpack.unpackb(sample.payload.to_bytes(), raw=False)
        with lock:
            latest["ref"] = ref
            count[0] += 1

    def on_status(sample: zenoh.Sample) -> None:
        if msgpack.unpackb(sample.payload.to_bytes(), raw=False).get("state") == "closed":
            closed.set()

    with zenoh.open(zenoh_config(connect)) as z:
        subs = [z.declare_subscriber(f"{base}/ref", on_ref)]
        subs.append(z.declare_subscriber(f"{base}/status", on_status))
        pub = z.declare_publisher(
            f"{base}/state", congestion_control=zenoh.CongestionControl.DROP, express=True
        )
        print(f"stand-in attached to {base}", flush=True)
        start = mid_limit_initial(z, args.model)
        names: list[str] = start["name"]
        q: list[float] = list(args.q) if args.q else start["position"]
        if len(q) != len(names):
            ap.error(f"--q needs {len(names)} values ({' '.join(names)}), got {len(q)}")
        dt = 1.0 / args.rate
        seq = 0
        lag_max = 0.0
        t0 = time.monotonic()
        next_t = t0
        while not closed.is_set() and time.monotonic() - t0 < args.duration:
            with lock:
                ref = latest.get("ref")
            if ref is not None:
                k = min(1.0, dt / args.servo_time)
                q = [m + (r - m) * k for m, r in zip(q, ref["position"], strict=True)]
                lag_max = max(
                    lag_max, max(abs(r - m) for m, r in zip(q, ref["position"], strict=True))
                )
            seq += 1
            state = {"seq": seq, "token": args.token, "joints": {"name": names, "position": q}}
            pub.put(msgpack.packb(state))
            next_t += dt
            closed.wait(max(0.0, next_t - time.monotonic()))
        for sub in subs:
            sub.undeclare()
        pub.undeclare()
    print(json.dumps({"refs": count[0], "states_sent": seq, "max_lag_rad": lag_max,
                      "session_closed": closed.is_set()}), flush=True)  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())

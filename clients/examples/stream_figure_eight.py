"""Stream a figure-eight target to a differential-IK session and print the tracking error.

Run against `make run` (or `ik-service`):

    python clients/examples/stream_figure_eight.py --model panda --duration 10

The eight lies in the y-z plane around the tip's initial position; each target carries the
feed-forward twist (the path's derivative). The last line printed is a JSON summary.
"""

from __future__ import annotations

import argparse
import json
import sys

import zenoh

from ik_client.figure_eight import stream_figure_eight
from ik_client.session import mid_limit_initial, open_session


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
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("connect/endpoints", json.dumps(args.connect or ["tcp/127.0.0.1:7447"]))
    with zenoh.open(conf) as z:
        # no robot here: the session starts at the mid-limit pose, given explicitly as `initial`
        # (a real arm's session starts from its measured joints: see robot_standin.py)
        initial = mid_limit_initial(z, args.model)
        with open_session(z, args.model, rate_hz=args.rate, tau=args.tau, queue_size=1,
                          initial=initial) as s:  # fmt: skip
            # the token lets a robot driver (robot_standin.py) publish measured joints
            print(f"session {s.sid} on {args.model} token {s.token}", flush=True)
            summary = stream_figure_eight(
                s,
                duration=args.duration,
                size=args.size,
                period=args.period,
                target_rate=args.target_rate,
                feed_forward=not args.no_feed_forward,
                report=lambda line: print(line, flush=True),
            )
    print(json.dumps(summary), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())

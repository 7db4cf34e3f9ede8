"""Solve IK with plain zenoh + msgpack: no ik_client, just the wire contract (schemas/README.md).

python clients/examples/plain_zenoh_solve.py [--connect tcp/127.0.0.1:7447]
"""

import argparse
import json

import msgpack
import zenoh

parser = argparse.ArgumentParser()
parser.add_argument("--connect", default="tcp/127.0.0.1:7447")
parser.add_argument("--model", default="panda")
args = parser.parse_args()

conf = zenoh.Config()
conf.insert_json5("mode", '"peer"')
conf.insert_json5("connect/endpoints", json.dumps([args.connect]))
conf.insert_json5("listen/endpoints", "[]")
conf.insert_json5("scouting/multicast/enabled", "false")

request = {
    "v": 1,
    "request_id": "plain-1",
    "target": {"position": [0.4, 0.1, 0.5], "orientation": [1.0, 0.0, 0.0, 0.0]},  # x y z w
}
with zenoh.open(conf) as session:
    replies = session.get(
        f"ik/v1/{args.model}/svc/solve",
        payload=msgpack.packb(request),
        encoding=zenoh.Encoding("application/msgpack"),
        timeout=5.0,
    )
    for reply in replies:  # take the first reply: exactly one answer per query
        if reply.ok is None:
            raise SystemExit(
                f"service rejected the bytes: {msgpack.unpackb(reply.err.payload.to_bytes())!r}"[
                    :200
                ]
            )
        r = msgpack.unpackb(reply.ok.payload.to_bytes())
        print(f"{r['error_name']} ({r['error_code']}) {r['message']}")
        if "solution" in r:
            for name, value in zip(r["solution"]["name"], r["solution"]["position"], strict=True):
                print(f"  {name:14s} {value: .6f}")
            res = r["residual"]
            print(f"  residual: {res['position']:.2e} m, {res['rotation']:.2e} rad")
        raise SystemExit(0 if r["error_code"] == 1 else 1)
    raise SystemExit("no reply: is ik-service running (make run)?")

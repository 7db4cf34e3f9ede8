"""What the ROS 2 adapter costs: msgpack solve latency with and without ``--ros2``, and compute_ik.

1. The same single panda solves (bare zenoh querier + msgpack, as ``e2e_bench.py``'s ``raw`` row)
   against a service started without and with ``--ros2``, alternating A B A B (``--rounds``) so
   that drifting machine load hits both; p50/p95/p99 per variant over all rounds, and the ratio
   of the p50s.
2. On the ``--ros2`` service: ``compute_ik`` over rmw_zenoh's wire (ALL_COMPLETE, no
   consolidation, 33-byte attachment, CDR) on the same targets, beside the msgpack solve.

    python bench/ros2_bench.py [--n 500] [--rounds 2] [--json-out FILE]

Prints a table, then one JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

sys.path.insert(0, str(Path(__file__).resolve().parent))
from e2e_bench import ServiceProc, e2e_raw, make_targets, summary
from ik_client import IKClient
from ik_service.ros2 import idl, rmw
from ik_service.ros2.cdr import Codec

IK = "moveit_msgs/srv/GetPositionIK"


def client_conf(endpoint: str) -> zenoh.Config:
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("listen/endpoints", "[]")
    return conf


def compute_ik(z: zenoh.Session, targets: list[dict[str, Any]]) -> tuple[list[float], float]:
    codec = Codec([f"{IK}_Request", f"{IK}_Response"])
    key = rmw.data_key(0, "/ik_service/compute_ik", idl.dds_type_name(IK), idl.type_hash(IK))
    gid = os.urandom(16)
    lat, ok = [], 0
    for i, t in enumerate(targets, 1):
        req = codec.new(f"{IK}_Request")
        r = req.ik_request
        r.group_name = "panda"
        p, q = r.pose_stamped.pose.position, r.pose_stamped.pose.orientation
        p.x, p.y, p.z = t["position"]
        q.x, q.y, q.z, q.w = t["orientation"]
        r.timeout.nanosec = 5_000_000  # the service's default timeout_ms
        payload = codec.encode(f"{IK}_Request", req)
        t0 = time.perf_counter()
        replies = z.get(key, payload=payload, attachment=rmw.encode_attachment(i, gid),
                        target=zenoh.QueryTarget.ALL_COMPLETE,
                        consolidation=zenoh.ConsolidationMode.NONE, timeout=10)  # fmt: skip
        for reply in replies:
            resp = codec.decode(f"{IK}_Response", reply.ok.payload.to_bytes())
            ok += resp.error_code.val == 1
        lat.append((time.perf_counter() - t0) * 1e3)
    return lat, ok / len(targets)


def run(variant: str, targets: list[dict[str, Any]], model: str) -> dict[str, Any]:
    extra = ("--ros2",) if variant == "ros2" else ()
    svc = ServiceProc(model, 2, *extra)
    try:
        with IKClient(svc.endpoint, timeout=120.0) as ik:
            svc.wait_ready(ik)
        with zenoh.open(client_conf(svc.endpoint)) as z:
            e2e_raw(z, model, targets[:30])  # warm-up
            out: dict[str, Any] = {"raw": e2e_raw(z, model, targets)}
            if variant == "ros2":
                compute_ik(z, targets[:30])
                out["compute_ik"], out["compute_ik_success"] = compute_ik(z, targets)
        return out
    finally:
        svc.stop()


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--model", default="panda")
    p.add_argument("--n", type=int, default=500)
    p.add_argument("--rounds", type=int, default=2)
    p.add_argument("--seed", type=int, default=12)
    p.add_argument("--json-out")
    args = p.parse_args()
    targets, _ = make_targets(args.model, args.n, args.seed)
    raw: dict[str, list[float]] = {"plain": [], "ros2": []}
    ros: list[float] = []
    success = []
    for _ in range(args.rounds):
        for variant in ("plain", "ros2"):
            out = run(variant, targets, args.model)
            raw[variant] += out["raw"]
            if variant == "ros2":
                ros += out["compute_ik"]
                success.append(out["compute_ik_success"])
    result = {
        "model": args.model,
        "n": args.n,
        "rounds": args.rounds,
        "loadavg": open("/proc/loadavg").read().split()[:3],
        "solve_without_ros2_ms": summary(raw["plain"]),
        "solve_with_ros2_ms": summary(raw["ros2"]),
        "p50_ratio_with_over_without": round(
            float(np.median(raw["ros2"]) / np.median(raw["plain"])), 3
        ),
        "compute_ik_ms": summary(ros),
        "compute_ik_success": round(float(np.mean(success)), 4),
    }
    print(f"{'case':<34}{'p50 ms':>10}{'p95 ms':>10}{'p99 ms':>10}")
    for name, key in (("msgpack solve, without --ros2", "solve_without_ros2_ms"),
                      ("msgpack solve, with --ros2", "solve_with_ros2_ms"),
                      ("ROS compute_ik (rmw_zenoh wire)", "compute_ik_ms")):  # fmt: skip
        s = result[key]
        print(f"{name:<34}{s['p50']:>10.3f}{s['p95']:>10.3f}{s['p99']:>10.3f}")
    print(f"p50 ratio with/without --ros2: {result['p50_ratio_with_over_without']}")
    print(json.dumps(result))
    if args.json_out:
        Path(args.json_out).write_text(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())

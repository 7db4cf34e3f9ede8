"""Benchmark of streaming differential-IK sessions.

Measures
1. tick compute time (in process, no I/O): the pure ``DiffIK.track`` step (dls and qp) and the
   whole ``Session.tick`` (state machine + reference message), without and with a tracer row hook;
2. tick lateness (start of a tick after its absolute deadline) p50/p99/max and overruns at 500 Hz
   and 1 kHz with 1 and 8 concurrent sessions: the sessions run in this process behind a real zenoh
   session (the service side: ``SessionManager``), a separate client process opens them and streams
   targets at 97 Hz, references are published over zenoh to it;
3. target-to-reference latency p50/p99, measured in the client process: from sending a target to
   receiving the first reference whose ``target_seq`` is that target's.

Usage::

    python bench/session_bench.py                    # everything (about 2.5 minutes)
    python bench/session_bench.py --quick            # short runs (about 30 s)
    python bench/session_bench.py --only compute

Prints a table and one JSON line (``RESULT {...}``).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

HERE = Path(__file__).resolve()

TARGET_RATE_HZ = 97.0
"""Targets per second from the client: not a divisor of the tick rates, so that the sends sweep
every phase of the tick period (at exactly 100 Hz the send/tick phase stays fixed and the
target-to-reference latency depends on that one phase)."""


def pct(values: list[float] | np.ndarray, q: float) -> float:
    return float(np.percentile(np.asarray(values, dtype=float), q)) if len(values) else math.nan


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def zconf(listen: list[str] | None = None, connect: list[str] | None = None):
    import zenoh

    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    if listen:
        conf.insert_json5("listen/endpoints", json.dumps(listen))
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps(connect))
    return conf


# -- 1. compute ----------------------------------------------------------------------------------


def bench_compute(n: int) -> list[dict[str, Any]]:
    import pinocchio as pin

    from ik_service.diffik import DiffIK, Session, SessionParams
    from ik_service.diffik.tick import warmup
    from ik_service.models import load_preset
    from ik_service.solver.types import pose_to_lists
    from ik_service.wire import codec

    warmup()
    rows = []
    for model in ("panda", "ur5"):
        robot = load_preset(model)
        q0 = robot.mid_values()
        for solver in ("dls", "qp"):
            params = SessionParams(rate_hz=500, solver=solver)
            core = DiffIK(robot, params, q0)
            pose = robot.fk(q0)
            times = []
            reps = n if solver == "dls" else n // 4
            for k in range(reps):
                target = pin.SE3(pose.rotation, pose.translation + 0.05 * np.sin([k * 0.01, 0, 0]))
                t0 = time.perf_counter_ns()
                core.track(target, None, params.dt)
                times.append(time.perf_counter_ns() - t0)
            rows.append(_row(f"DiffIK.track {model} {solver}", times))
        for hook in (False, True):
            sink: list[dict] = []
            s = Session(
                "bench",
                model,
                robot,
                SessionParams(rate_hz=500, stale_timeout=60, idle_timeout=1e4),
                q0,
                publish_ref=codec.ref_message,  # what the service does with each reference
                publish_status=codec.status_message,
                on_tick=(lambda r: None) if hook else None,  # the tracer's tick record
            )
            p, o = pose_to_lists(robot.fk(q0))
            times = []
            for k in range(n):
                s.offer_target(codec.target_command(
                    {"seq": k, "pose": {"position": [p[0] + 0.05 * math.sin(k * 0.01), p[1], p[2]],
                                        "orientation": o}}
                ))  # fmt: skip
                t0 = time.perf_counter_ns()
                s.tick()
                times.append(time.perf_counter_ns() - t0)
            del sink
            rows.append(_row(f"Session.tick {model}{' +row' if hook else ''}", times))
    return rows


def _row(name: str, ns: list[int]) -> dict[str, Any]:
    us = np.asarray(ns) / 1e3
    return {"case": name, "n": len(us), "p50_us": pct(us, 50), "p99_us": pct(us, 99),
            "max_us": float(us.max())}  # fmt: skip


# -- 2 + 3. timing over zenoh --------------------------------------------------------------------


def client_main(args: argparse.Namespace) -> int:
    """Client process: open sessions, stream targets, measure target-to-reference latency."""
    import zenoh

    from ik_client.session import mid_limit_initial, open_session

    lat: list[float] = []
    parts: list[tuple[float, float, float]] = []
    sent: dict[int, int] = {}
    lock = threading.Lock()
    seen = [0]

    def on_ref(ref: dict) -> None:
        seq = ref.get("target_seq")
        if seq is None or seq <= seen[0]:
            return
        now = time.monotonic_ns()
        wall = time.time_ns()
        with lock:
            t = sent.pop(seq, None)
            seen[0] = seq
        if t is not None:
            total = (now - t) / 1e6
            lat.append(total)
            out_ms = (wall - ref["stamp_ns"]) / 1e6  # publish -> here (same machine clock)
            age_ms = 1e3 * (ref.get("target_age_s") or 0.0)  # arrival -> tick start
            parts.append((total - age_ms - out_ms, age_ms, out_ms))

    with zenoh.open(zconf(connect=[args.connect])) as z:
        sessions = []
        initial = mid_limit_initial(z, "panda")  # no robot in the benchmark: start mid-limit
        for i in range(args.sessions):
            sessions.append(
                open_session(z, "panda", rate_hz=args.rate, stale_timeout=0.5, idle_timeout=600,
                             on_ref=on_ref if i == 0 else None, queue_size=1, initial=initial)
            )  # fmt: skip
        print("OPEN", json.dumps([s.sid for s in sessions]), flush=True)
        poses = [s.pose for s in sessions]
        period = 1.0 / args.target_rate
        ev = threading.Event()
        t0 = time.monotonic()
        nxt = t0
        k = 0
        while time.monotonic() - t0 < args.duration:
            k += 1
            for i, (s, pose) in enumerate(zip(sessions, poses, strict=True)):
                p = list(pose["position"])
                p[1] += 0.05 * math.sin(2 * math.pi * 0.25 * (time.monotonic() - t0))
                if i == 0:
                    with lock:
                        sent[s._seq + 1] = time.monotonic_ns()
                s.send_target({"position": p, "orientation": pose["orientation"]})
            nxt += period
            ev.wait(max(0.0, nxt - time.monotonic()))
        status = [dict(s.status or {}) for s in sessions]
        for s in sessions:
            s.close()
    arr = np.asarray(parts) if parts else np.zeros((0, 3))
    split = {
        name: [pct(arr[:, i], 50), pct(arr[:, i], 99)]
        for i, name in enumerate(("in_and_compute", "wait_for_tick", "out"))
    }
    print(
        "RESULT", json.dumps({"latency_ms": lat, "split_ms": split, "status": status}), flush=True
    )
    return 0


def bench_timing(
    rate: float, sessions: int, duration: float, threads: int, rt: int | None
) -> dict[str, Any]:

    from ik_service.wire.config import ServiceConfig, SessionsConfig
    from ik_service.wire.service import IKService

    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    lateness: list[int] = []
    compute: list[int] = []
    sessions_config = SessionsConfig(
        threads=threads,
        realtime_priority=SessionsConfig.realtime_priority if rt is None else rt,
        switch_interval=float(os.environ.get("SWITCH_INTERVAL", "0.001")),
    )
    config = ServiceConfig(
        models=["panda"], workers=1, data_dir=None, fast_path=False, sessions=sessions_config
    )
    svc = IKService(config, zconf(listen=[ep]))

    def hook(session: Any, late: int, comp: int) -> None:
        lateness.append(late)
        compute.append(comp)

    svc.sessions.tick_hook = hook  # before start: the schedulers take it when they start
    svc.start()
    mgr = svc.sessions
    try:
        cmd = [sys.executable, str(HERE), "--role", "client", "--connect", ep,
               "--rate", str(rate), "--sessions", str(sessions), "--duration", str(duration),
               "--target-rate", str(TARGET_RATE_HZ)]  # fmt: skip
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True)
        out, _ = proc.communicate(timeout=duration + 60)
        result = None
        for line in out.splitlines():
            if line.startswith("RESULT "):
                result = json.loads(line[7:])
        realtime = all(s.realtime for s in mgr._schedulers)
    finally:
        svc.close()
    assert result is not None, out
    status = result["status"]
    ticks = sum(st.get("ticks", 0) for st in status)
    overruns = sum(st.get("overruns", 0) for st in status)
    lat_ms = np.asarray(lateness) / 1e6
    # ignore the first 0.5 s of each run (sessions opening, caches warming)
    skip = int(0.5 * rate * sessions)
    lat_ms = lat_ms[skip:] if lat_ms.size > 2 * skip else lat_ms
    t2r = result["latency_ms"]
    return {
        "rate_hz": rate,
        "sessions": sessions,
        "threads": threads,
        "realtime": realtime,
        "duration_s": duration,
        "ticks": ticks,
        "overruns": overruns,
        "overrun_pct": 100.0 * overruns / max(1, ticks + overruns),
        "lateness_p50_ms": pct(lat_ms, 50),
        "lateness_p99_ms": pct(lat_ms, 99),
        "lateness_max_ms": float(lat_ms.max()) if lat_ms.size else math.nan,
        "compute_p50_us": pct(np.asarray(compute) / 1e3, 50),
        "compute_p99_us": pct(np.asarray(compute) / 1e3, 99),
        "compute_max_us": float(np.max(compute)) / 1e3 if compute else math.nan,
        "compute_over_half_period": int(np.sum(np.asarray(compute) > 0.5e9 / rate)),
        "t2r_n": len(t2r),
        "t2r_p50_ms": pct(t2r, 50),
        "t2r_p99_ms": pct(t2r, 99),
        "t2r_split_p50_p99_ms": result.get("split_ms"),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    ap.add_argument("--role", default="bench", choices=["bench", "client"])
    ap.add_argument("--only", choices=["compute", "timing"], default=None)
    ap.add_argument("--quick", action="store_true", help="short runs")
    ap.add_argument("--connect", default="")
    ap.add_argument("--rate", type=float, default=500)
    ap.add_argument("--sessions", type=int, default=1)
    ap.add_argument("--duration", type=float, default=10)
    ap.add_argument("--target-rate", type=float, default=TARGET_RATE_HZ)
    ap.add_argument("--realtime", type=int, default=None, metavar="PRIO",
                    help="SCHED_FIFO priority of the tick threads (0: normal policy; default: the "
                         "SessionManager default)")  # fmt: skip
    ap.add_argument("--cases", default="", help="e.g. 1000x1,500x8 (rate x sessions)")
    args = ap.parse_args()
    if args.role == "client":
        return client_main(args)
    out: dict[str, Any] = {
        "date": time.strftime("%Y-%m-%d %H:%M:%S"),
        "machine": f"{platform.machine()} {os.cpu_count()} cpus, load {os.getloadavg()}",
        "python": platform.python_version(),
    }
    if args.only in (None, "compute"):
        rows = bench_compute(2000 if args.quick else 10000)
        out["compute"] = rows
        print(f"{'case':32s} {'n':>6s} {'p50 us':>8s} {'p99 us':>8s} {'max us':>8s}")
        for r in rows:
            print(
                f"{r['case']:32s} {r['n']:6d} {r['p50_us']:8.1f} {r['p99_us']:8.1f}"
                f" {r['max_us']:8.1f}"
            )
    if args.only in (None, "timing"):
        q = args.quick
        cases = [
            (1000.0, 1, 10.0 if q else 60.0, 1),
            (500.0, 1, 5.0 if q else 20.0, 1),
            (500.0, 8, 5.0 if q else 20.0, 1),
            (1000.0, 8, 5.0 if q else 20.0, 1),
            (500.0, 8, 5.0 if q else 20.0, 8),
        ]
        out["timing"] = []
        print(
            f"\n{'rate':>6s} {'sess':>4s} {'thr':>3s} {'dur s':>6s} {'ticks':>7s} {'overruns':>9s}"
            f" {'late p50':>9s} {'p99':>7s} {'max':>7s} {'t2r p50':>8s} {'t2r p99':>8s}  (ms)"
        )
        if args.cases:
            picked = {tuple(c.split("x")) for c in args.cases.split(",")}
            cases = [c for c in cases if (f"{c[0]:.0f}", str(c[1])) in picked]
        for rate, n, dur, thr in cases:
            r = bench_timing(rate, n, dur, thr, args.realtime)
            out["timing"].append(r)
            split = r.get("t2r_split_p50_p99_ms") or {}
            print(
                f"{'':6s} t2r split p50/p99 ms: "
                + ", ".join(f"{k} {v[0]:.3f}/{v[1]:.3f}" for k, v in split.items())
            )
            print(
                f"{'':6s} compute p50 {r['compute_p50_us']:.1f} p99 {r['compute_p99_us']:.1f}"
                f" max {r['compute_max_us']:.0f} us; > half period: {r['compute_over_half_period']}"
            )
            print(
                f"{rate:6.0f} {n:4d} {thr:3d} {dur:6.0f} {r['ticks']:7d} {r['overruns']:5d}"
                f" {r['overrun_pct']:5.2f}% {r['lateness_p50_ms']:7.3f} {r['lateness_p99_ms']:7.3f}"
                f" {r['lateness_max_ms']:7.2f} {r['t2r_p50_ms']:8.3f} {r['t2r_p99_ms']:8.3f}",
                flush=True,
            )
    out["load_after"] = os.getloadavg()
    print("RESULT " + json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Tracing overhead: the real session loop at 500 Hz with tracing off and on.

Runs the real ``ik_service.diffik`` Session in the real tick Scheduler (one thread, absolute
deadlines) on panda, with a feeder thread offering a figure-eight target at 100 Hz (as
``clients/examples/stream_figure_eight.py`` does over zenoh) and ``publish_ref`` packing the
reference with msgpack (the wire work minus the zenoh put). The two conditions alternate, so a
load change on the shared machine hits both:

- ``off``: no hook (the session builds nothing for tracing);
- ``rows``: ``on_tick`` is a no-op: the session builds its tick record (a tuple of raw values),
  which is dropped: the session's own cost of tracing;
- ``on``: ``on_tick=tracer.row_factory(...)`` (what the service attaches) with a real Tracer
  writing an .rrd (logger thread every 80 ms, URDF robot, send_columns).

Measured per tick (from the scheduler's ``on_tick`` hook): the tick's compute time (the tick
itself, including building the tick record and appending it), the lateness of its start, and the
process
CPU time per tick (``time.process_time``: every thread, so it includes the logger thread and
rerun's own threads). Prints a table and a JSON line.

    .venv/bin/python bench/trace_bench.py --rounds 3 --duration 5
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import msgpack
import numpy as np

from ik_service.diffik import Scheduler, Session, SessionParams
from ik_service.diffik.tick import warmup
from ik_service.models import Registry
from ik_service.solver.types import pose_to_lists
from ik_service.trace import TraceConfig
from ik_service.trace.tracer import Tracer
from ik_service.wire import codec


def percentile(xs: list[float], p: float) -> float:
    return float(np.percentile(np.asarray(xs), p)) if xs else math.nan


def run_one(
    registry: Registry, mode: str, duration: float, rate: float, out_dir: Path, tag: str
) -> dict[str, Any]:
    robot = registry.get("panda")
    tracer = None
    hooks: dict[str, Any] = {}
    if mode == "on":
        tracer = Tracer(TraceConfig(save_dir=out_dir, run_name=tag), registry.get).start()
        hooks["on_tick"] = tracer.row_factory("panda", tag)  # what the service attaches
    elif mode == "rows":
        hooks["on_tick"] = _discard
    compute: list[int] = []
    lateness: list[int] = []
    packb = msgpack.packb
    sent = [0]

    def publish_ref(ref: Any) -> None:
        packb(codec.ref_message(ref))

    def publish_status(status: Any) -> None:
        packb(codec.status_message(status))

    sess = Session(
        tag,
        "panda",
        robot,
        SessionParams(rate_hz=rate),
        robot.mid_values(),
        publish_ref=publish_ref,
        publish_status=publish_status,
        require_liveliness=False,
        **hooks,
    )
    c, quat = pose_to_lists(robot.fk(robot.mid_values()))
    stop = threading.Event()

    def feeder() -> None:
        t0 = time.monotonic()
        seq = 0
        while not stop.wait(0.01):
            t = time.monotonic() - t0
            w = 2 * math.pi / 4.0
            pos = [c[0], c[1] + 0.1 * math.sin(w * t), c[2] + 0.05 * math.sin(2 * w * t)]
            twist = [0.0, 0.1 * w * math.cos(w * t), 0.1 * w * math.cos(2 * w * t), 0.0, 0.0, 0.0]
            seq += 1
            sess.offer_target(
                codec.target_command(
                    {"seq": seq, "pose": {"position": pos, "orientation": quat}, "twist": twist}
                )
            )
            sent[0] += 1

    def on_tick(_s: Any, late_ns: int, comp_ns: int) -> None:
        compute.append(comp_ns)
        lateness.append(late_ns)

    sched = Scheduler(name=f"bench-{tag}", on_tick=on_tick)
    feed = threading.Thread(target=feeder, daemon=True)
    feed.start()
    sched.add(sess)
    sched.start()
    # Warm up for 1 s: the first flush loads the URDF (meshes) once per session; measure after.
    time.sleep(1.0)
    compute.clear()
    lateness.clear()
    ticks0 = sess.count.ticks
    overruns0 = sess.overruns
    load0 = os.getloadavg()[0]
    cpu0, wall0 = time.process_time(), time.perf_counter()
    flush0 = tracer.stats() if tracer else None
    deadline = time.monotonic() + duration
    while time.monotonic() < deadline:
        time.sleep(0.05)
    sched.stop()
    cpu1, wall1 = time.process_time(), time.perf_counter()
    stop.set()
    feed.join(timeout=2)
    ticks = sess.count.ticks - ticks0
    stats = None
    flush_ms = flush_cpu_ms = 0.0
    if tracer is not None:
        mid = tracer.stats()
        assert flush0 is not None
        n_flushes = max(mid.flushes - flush0.flushes, 1)
        flush_ms = 1e3 * (mid.flush_seconds - flush0.flush_seconds) / n_flushes
        flush_cpu_ms = 1e3 * (mid.flush_cpu_seconds - flush0.flush_cpu_seconds) / n_flushes
        tracer.flush()
        tracer.close()
        stats = tracer.stats()
    comp_us = [x / 1e3 for x in compute]
    late_us = [x / 1e3 for x in lateness]
    return {
        "mode": mode,
        "ticks": ticks,
        "wall_s": wall1 - wall0,
        "tick_rate_hz": ticks / (wall1 - wall0),
        "compute_us_p50": percentile(comp_us, 50),
        "compute_us_p90": percentile(comp_us, 90),
        "compute_us_p99": percentile(comp_us, 99),
        "compute_us_mean": statistics.fmean(comp_us) if comp_us else math.nan,
        "lateness_us_p50": percentile(late_us, 50),
        "lateness_us_p99": percentile(late_us, 99),
        "cpu_us_per_tick": 1e6 * (cpu1 - cpu0) / max(ticks, 1),
        "overruns": sess.overruns - overruns0,
        "rows_logged": stats.rows_logged if stats else 0,
        "rows_dropped": stats.rows_dropped if stats else 0,
        "flush_ms_mean": flush_ms,
        "flush_cpu_ms_mean": flush_cpu_ms,
        "rrd_bytes": sum(f.stat().st_size for f in stats.files) if stats else 0,
        "load1": 0.5 * (load0 + os.getloadavg()[0]),  # 1-min load average (whole machine)
    }


def _discard(record: tuple[Any, ...]) -> None:
    """An on_tick that drops the record: isolates the session's cost of building it."""


def append_cost(n: int = 200_000) -> float:
    """Cost of one tick-record append [ns] (the hook ``row_factory`` returns), logger idle."""
    from ik_service.trace.columns import RowBuffer

    buf = RowBuffer(n + 1)
    record = ()
    t0 = time.perf_counter_ns()
    for _ in range(n):
        buf.append(record)
    return (time.perf_counter_ns() - t0) / n


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--duration", type=float, default=5.0, help="seconds per run")
    ap.add_argument("--rate", type=float, default=500.0, help="tick rate [Hz]")
    ap.add_argument("--json", type=Path, default=None, help="also write the JSON here")
    ap.add_argument(
        "--switch-interval",
        type=float,
        default=0.001,
        help="sys.setswitchinterval [s]; the session manager sets 0.001 in the service",
    )
    args = ap.parse_args()
    sys.setswitchinterval(args.switch_interval)
    registry = Registry.with_presets(["panda"])
    warmup()
    runs: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory() as tmp:
        run_one(registry, "on", 0.5, args.rate, Path(tmp), "warm")  # load rerun, numba, caches
        modes = ["off", "rows", "on"]
        for r in range(args.rounds):
            for mode in modes if r % 2 == 0 else modes[::-1]:
                runs.append(
                    run_one(registry, mode, args.duration, args.rate, Path(tmp), f"r{r}{mode}")
                )
    summary: dict[str, Any] = {}
    for label in modes:
        sel = [x for x in runs if x["mode"] == label]
        summary[label] = {k: statistics.median(x[k] for x in sel) for k in sel[0] if k != "mode"}
    off, on = summary["off"], summary["on"]
    summary["overhead_compute_p50_pct"] = 100 * (on["compute_us_p50"] / off["compute_us_p50"] - 1)
    summary["overhead_compute_mean_pct"] = 100 * (
        on["compute_us_mean"] / off["compute_us_mean"] - 1
    )
    summary["overhead_cpu_per_tick_pct"] = 100 * (
        on["cpu_us_per_tick"] / off["cpu_us_per_tick"] - 1
    )
    rows = summary["rows"]
    # The tracer's own share: on versus rows (the session builds the rows in both).
    summary["tracer_compute_p50_pct"] = 100 * (on["compute_us_p50"] / rows["compute_us_p50"] - 1)
    summary["tracer_compute_mean_pct"] = 100 * (on["compute_us_mean"] / rows["compute_us_mean"] - 1)
    summary["rows_compute_p50_pct"] = 100 * (rows["compute_us_p50"] / off["compute_us_p50"] - 1)
    summary["append_ns"] = append_cost()
    summary["config"] = {
        "rounds": args.rounds,
        "duration_s": args.duration,
        "rate_hz": args.rate,
        "python": platform.python_version(),
        "machine": platform.machine(),
        "switch_interval_s": args.switch_interval,
    }
    print(
        f"{'':10} {'ticks/s':>8} {'tick p50':>9} {'p90':>7} {'p99':>7} {'mean':>7} "
        f"{'late p50':>9} {'late p99':>9} {'cpu/tick':>9} {'overruns':>8}"
    )
    for label in modes:
        s = summary[label]
        print(
            f"{label:10}"
            f" {s['tick_rate_hz']:8.1f} {s['compute_us_p50']:8.1f}u {s['compute_us_p90']:6.1f}u"
            f" {s['compute_us_p99']:6.1f}u {s['compute_us_mean']:6.1f}u"
            f" {s['lateness_us_p50']:8.1f}u"
            f" {s['lateness_us_p99']:8.1f}u {s['cpu_us_per_tick']:8.1f}u {s['overruns']:8.0f}"
        )
    print(
        f"session tick record (rows vs off): tick compute p50"
        f" {summary['rows_compute_p50_pct']:+.1f} %;"
        f" tracer (on vs rows): p50 {summary['tracer_compute_p50_pct']:+.1f} %, mean"
        f" {summary['tracer_compute_mean_pct']:+.1f} %"
    )
    print(
        f"overhead (on vs off): tick compute p50 {summary['overhead_compute_p50_pct']:+.1f} %,"
        " mean "
        f"{summary['overhead_compute_mean_pct']:+.1f} %; process CPU per tick "
        f"{summary['overhead_cpu_per_tick_pct']:+.1f} %; append {summary['append_ns']:.0f} ns; "
        f"flush {on['flush_ms_mean']:.2f} ms (logger CPU {on['flush_cpu_ms_mean']:.2f} ms) every"
        f" 80 ms; rows dropped {on['rows_dropped']:.0f}"
    )
    loads = [x["load1"] for x in runs]
    print(f"machine load (1-min average) during the runs: {min(loads):.2f} to {max(loads):.2f}")
    text = json.dumps({"summary": summary, "runs": runs})
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

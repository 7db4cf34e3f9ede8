"""End-to-end benchmark of the zenoh service.

1. Single solves: latency from a client process (p50/p95/p99) over zenoh on loopback, beside the
   in-process ``IKSolver.solve`` on the same targets and options (``rng_seed = index``). Measured
   with the ``ik_client`` library and with a bare zenoh querier + msgpack (no client library);
   then (unless ``--no-compare``) the bare querier against a service run with ``--no-fast-path``
   (every solve through the worker processes), and the time the in-process first pass holds the
   GIL on an unreachable target.
   The IKClient p50 is also given above the floor (the do-nothing queryable's p50) in the run.
2. Batch throughput: one request (``spread=False``) of N panda targets against a service with 1,
   then 2, worker processes (median of ``--repeats`` runs); solves per second and the speed-up.
3. Edge validation cost: fastjsonschema per message; the service's own share of a single solve
   (``Solves.on_solve`` in-process on a stand-in query, minus the solve alone).

    python bench/e2e_bench.py [--n 500] [--batch 2000] [--no-compare] [--json-out FILE]

Prints a table, then one JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import ik_contract
import msgpack
import numpy as np
import zenoh

from ik_client import IKClient
from ik_service.models import Registry
from ik_service.solver import IKSolver, SolveOptions, pose_to_lists

ROOT = Path(__file__).resolve().parents[1]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def pct(values: list[float], p: float) -> float:
    return float(np.percentile(np.asarray(values), p))


def summary(values_ms: list[float]) -> dict[str, float]:
    return {k: round(pct(values_ms, q), 4) for k, q in (("p50", 50), ("p95", 95), ("p99", 99))}


def make_targets(model: str, n: int, seed: int) -> tuple[list[dict[str, Any]], Any]:
    robot = Registry.with_presets([model]).get(model)
    rng = np.random.default_rng(seed)
    targets = []
    for _ in range(n):
        p, q = pose_to_lists(robot.fk(robot.random_values(rng)))
        targets.append({"position": p, "orientation": q})
    return targets, robot


def in_process(robot: Any, targets: list[dict[str, Any]]) -> tuple[list[float], float]:
    from ik_service.wire.handlers import target_pose

    solver = IKSolver(robot)
    for t in targets[:20]:  # warm-up (compiled kernels)
        solver.solve(target_pose(t), None, SolveOptions(rng_seed=0))
    lat, ok = [], 0
    for i, t in enumerate(targets):
        pose = target_pose(t)
        opts = SolveOptions(rng_seed=i)
        t0 = time.perf_counter()
        r = solver.solve(pose, None, opts)
        lat.append((time.perf_counter() - t0) * 1e3)
        ok += r.success
    return lat, ok / len(targets)


class ServiceProc:
    def __init__(self, model: str, workers: int, *extra: str) -> None:
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.log = tempfile.NamedTemporaryFile(prefix="ik-e2e-", suffix=".log", delete=False)
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "ik_service.wire.main", "--listen", self.endpoint,
             "--models", model, "--workers", str(workers), "--max-batch", "100000",
             "--max-queued-targets", "100000", "--max-work-ms", "1e9",
             "--log-level", "warning", "--no-data-dir", *extra],
            cwd=ROOT, stdout=subprocess.DEVNULL, stderr=self.log,
        )  # fmt: skip

    def wait_ready(self, client: IKClient, timeout: float = 120.0) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"ik-service exited: {Path(self.log.name).read_text()}")
            if client.services(timeout=0.5):
                return
        raise RuntimeError("ik-service not ready")

    def stop(self) -> None:
        self.proc.send_signal(signal.SIGTERM)
        self.proc.wait(timeout=60)
        os.unlink(self.log.name)


def e2e_client(
    ik: IKClient, model: str, targets: list[dict[str, Any]]
) -> tuple[list[float], float, list[float]]:
    for t in targets[:20]:
        ik.solve(model, t, rng_seed=0)
    lat, ok, solve = [], 0, []
    for i, t in enumerate(targets):
        t0 = time.perf_counter()
        r = ik.solve(model, t, rng_seed=i)
        lat.append((time.perf_counter() - t0) * 1e3)
        ok += r.success
        solve.append(r.solve_us / 1e3)
    return lat, ok / len(targets), solve


def e2e_raw(z: zenoh.Session, model: str, targets: list[dict[str, Any]]) -> list[float]:
    q = z.declare_querier(
        f"ik/v1/{model}/svc/solve",
        consolidation=zenoh.ConsolidationMode.NONE,
        timeout=10,
        express=True,
    )
    lat = []
    for i, t in enumerate(targets):
        payload = msgpack.packb({"v": 1, "request_id": i, "target": t, "rng_seed": i})
        t0 = time.perf_counter()
        for reply in q.get(payload=payload):
            msgpack.unpackb(reply.ok.payload.to_bytes())
            break
        lat.append((time.perf_counter() - t0) * 1e3)
    q.undeclare()
    return lat


def batch_run(
    model: str, workers: int, targets: list[dict[str, Any]], repeats: int
) -> dict[str, Any]:
    svc = ServiceProc(model, workers)
    try:
        with IKClient(svc.endpoint, timeout=120.0) as ik:
            svc.wait_ready(ik)
            ik.solve_batch(model, targets[:200], spread=False)  # warm-up
            times, raw_times, solved = [], [], 0
            payload = msgpack.packb({"v": 1, "targets": targets, "rng_seed": 1})
            for _ in range(repeats):
                t0 = time.perf_counter()
                results = ik.solve_batch(model, targets, rng_seed=1, timeout=300, spread=False)
                times.append(time.perf_counter() - t0)
                solved = sum(r.success for r in results)
                # the same batch with a bare querier: the service's own time plus the transfer
                t0 = time.perf_counter()
                replies = ik.session.get(  # type: ignore[union-attr]
                    f"ik/v1/{model}/svc/solve",
                    payload=payload,
                    consolidation=zenoh.ConsolidationMode.NONE,
                    timeout=300,
                )
                reply = next(iter(replies))
                assert len(msgpack.unpackb(reply.ok.payload.to_bytes())["results"]) == len(targets)
                raw_times.append(time.perf_counter() - t0)
        wall = statistics.median(times)
        raw_wall = statistics.median(raw_times)
        return {
            "raw_wall_s": round(raw_wall, 4),
            "raw_solves_per_s": round(len(targets) / raw_wall, 1),
            "workers": workers,
            "targets": len(targets),
            "wall_s": round(wall, 4),
            "all_wall_s": [round(t, 4) for t in times],
            "solves_per_s": round(len(targets) / wall, 1),
            "success_rate": round(solved / len(targets), 4),
        }
    finally:
        svc.stop()


_ECHO = """
import json, sys, threading, zenoh
c = zenoh.Config()
c.insert_json5("mode", '"peer"')
c.insert_json5("listen/endpoints", json.dumps([sys.argv[1]]))
c.insert_json5("scouting/multicast/enabled", "false")
s = zenoh.open(c)
reply = bytes(600)
def cb(q):
    q.reply(q.key_expr, reply, express=True)
    q.drop()
qa = s.declare_queryable("ik/v1/echo/svc/solve", cb, complete=True)
print("up", flush=True)
sys.stdin.read()
qa.undeclare()
s.close()
"""


def zenoh_floor(n: int) -> dict[str, float]:
    """Round trip to a Python queryable that answers a fixed 600-byte reply at once [ms]."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    proc = subprocess.Popen(
        [sys.executable, "-c", _ECHO, ep], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True
    )
    try:
        assert proc.stdout is not None and proc.stdout.readline().strip() == "up"
        with IKClient(ep, timeout=5.0) as ik:
            assert ik.session is not None
            q = ik.session.declare_querier(
                "ik/v1/echo/svc/solve", consolidation=zenoh.ConsolidationMode.NONE, express=True
            )
            payload = msgpack.packb({"v": 1, "target": {"position": [0, 0, 0]}})
            lat = []
            for i in range(n + 50):
                t0 = time.perf_counter()
                for reply in q.get(payload=payload):
                    reply.ok.payload.to_bytes()
                    break
                if i >= 50:
                    lat.append((time.perf_counter() - t0) * 1e3)
        return summary(lat)
    finally:
        proc.stdin.close()  # type: ignore[union-attr]
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=10)


def first_pass_bound(model: str, n: int = 300) -> dict[str, Any]:
    """How long the service's in-process first pass holds the GIL on an unreachable target [ms].

    The pass is one compiled call (``IKSolver.solve`` with the service's first-pass options); a
    target 3 m away fails every attempt, the worst case for the fast path.
    """
    import dataclasses

    import pinocchio as pin

    from ik_service.wire.solves import FAST_BUDGET_MS, FAST_RESTARTS

    robot = Registry.with_presets([model]).get(model)
    solver = IKSolver(robot)
    solver.warm_up()
    reach = robot.fk(robot.mid_values())
    far = pin.SE3(reach.rotation, reach.translation + np.array([3.0, 0.0, 0.0]))
    out: dict[str, Any] = {"max_restarts": FAST_RESTARTS, "budget_ms": FAST_BUDGET_MS}
    for record in (False, True):
        opts = dataclasses.replace(
            SolveOptions(record=record, rng_seed=1),
            max_restarts=FAST_RESTARTS,
            timeout_ms=FAST_BUDGET_MS,
        )
        lat = []
        for _ in range(n):
            t0 = time.perf_counter()
            r = solver.solve(far, None, opts)
            lat.append((time.perf_counter() - t0) * 1e3)
        row = summary(lat)
        row["max"] = round(max(lat), 4)
        row["attempts"] = r.restarts + 1
        out["record" if record else "plain"] = row
    return out


class _Payload:
    def __init__(self, data: bytes) -> None:
        self.data = data

    def to_bytes(self) -> bytes:
        return self.data


class _Query:
    """What ``Solves.on_solve`` reads of a zenoh query (payload, key, source) and its reply."""

    key_expr = "ik/v1/panda/svc/solve"
    source_info = None

    def __init__(self, data: bytes) -> None:
        self.payload = _Payload(data)
        self.replied: bytes | None = None

    def reply(self, key: Any, payload: bytes, **_: Any) -> None:
        self.replied = payload

    def drop(self) -> None:
        pass


def service_path(model: str, targets: list[dict[str, Any]]) -> dict[str, Any]:
    """The service process's own work per single solve, in-process (no zenoh, no client).

    ``Solves.on_solve`` on a stand-in query for each target (decode, schema check, options,
    limits, deadline, the first pass, reply fields, encoding), its p50, against the p50 of the
    first pass's ``IKSolver.solve`` alone; the difference is the service's overhead on the solve
    path. Targets the first pass does not solve are left out (they go to a worker).
    """
    from ik_service.wire import handlers
    from ik_service.wire.config import Limits
    from ik_service.wire.solves import Solves
    from ik_service.wire.worker import SolverState

    registry = Registry.with_presets([model])
    local = SolverState(None, Limits(), registry=registry)

    class NoPool:  # a solve the first pass leaves goes nowhere (and is not counted)
        def submit(self, task: Any) -> None:
            pass

    solves = Solves(registry, NoPool(), local, Limits())  # type: ignore[arg-type]
    total, solve_only = [], []
    solver = local.solvers[model]
    first = solves._first_options_of(handlers.base_options({}, Limits()))
    for i, t in enumerate(targets):
        raw = msgpack.packb({"v": 1, "request_id": i, "target": t, "rng_seed": i})
        pose = handlers.target_pose(t)
        t0 = time.perf_counter()
        r = solver.solve(pose, None, first.with_rng_seed(i))
        t1 = time.perf_counter()
        if not r.success:
            continue
        q = _Query(raw)
        t2 = time.perf_counter()
        solves.on_solve(q, model, q.key_expr)  # type: ignore[arg-type]
        t3 = time.perf_counter()
        if q.replied is None:
            continue
        total.append((t3 - t2) * 1e3)
        solve_only.append((t1 - t0) * 1e3)
    out = {
        "n": len(total),
        "on_solve_ms": summary(total),
        "first_pass_solve_ms": summary(solve_only),
    }
    out["overhead_p50_ms"] = round(pct(total, 50) - pct(solve_only, 50), 4)
    return out


def validation_cost() -> dict[str, float]:
    import timeit

    out = {}
    for name in ("solve_request.single", "solve_request.options", "fk_request.panda"):
        msg = ik_contract.examples()[name]
        v = ik_contract.validator(name.split(".")[0])
        n = 5000
        out[name] = round(
            min(timeit.repeat(lambda v=v, msg=msg: v(msg), number=n, repeat=5)) / n * 1e6, 2
        )
    return out


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--model", default="panda")
    p.add_argument("--n", type=int, default=500, help="single solves")
    p.add_argument("--batch", type=int, default=2000, help="targets in the batch")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--latency-workers", type=int, default=2)
    p.add_argument("--seed", type=int, default=12)
    p.add_argument(
        "--no-compare", action="store_true", help="skip the run with --no-fast-path (workers only)"
    )
    p.add_argument("--json-out")
    args = p.parse_args()

    floor = zenoh_floor(args.n)
    targets, robot = make_targets(args.model, args.n, args.seed)
    inproc_lat, inproc_ok = in_process(robot, targets)

    svc = ServiceProc(args.model, args.latency_workers)
    try:
        with IKClient(svc.endpoint, timeout=10.0) as ik:
            svc.wait_ready(ik)
            client_lat, client_ok, server_solve = e2e_client(ik, args.model, targets)
            raw_lat = e2e_raw(ik.session, args.model, targets)  # type: ignore[arg-type]
    finally:
        svc.stop()
    workers_lat: list[float] = []
    if not args.no_compare:  # the same single solves with every solve sent to the workers
        svc = ServiceProc(args.model, args.latency_workers, "--no-fast-path")
        try:
            with IKClient(svc.endpoint, timeout=10.0) as ik:
                svc.wait_ready(ik)
                e2e_client(ik, args.model, targets[:50])  # warm-up
                workers_lat = e2e_raw(ik.session, args.model, targets)  # type: ignore[arg-type]
        finally:
            svc.stop()
    bound = first_pass_bound(args.model)
    path = service_path(args.model, targets)

    batch_targets, _ = make_targets(args.model, args.batch, args.seed + 1)
    b1 = batch_run(args.model, 1, batch_targets, args.repeats)
    b2 = batch_run(args.model, 2, batch_targets, args.repeats)
    speedup = b1["wall_s"] / b2["wall_s"]
    speedup_raw = b1["raw_wall_s"] / b2["raw_wall_s"]

    result = {
        "model": args.model,
        "cpus": os.cpu_count(),
        "load_avg": os.getloadavg(),
        "single": {
            "n": args.n,
            "in_process_ms": summary(inproc_lat),
            "in_process_success": round(inproc_ok, 4),
            "e2e_client_ms": summary(client_lat),
            "e2e_client_success": round(client_ok, 4),
            "e2e_raw_zenoh_ms": summary(raw_lat),
            "service_solve_ms": summary(server_solve),
            "overhead_p50_ms": round(pct(client_lat, 50) - pct(inproc_lat, 50), 4),
            "overhead_p50_raw_ms": round(pct(raw_lat, 50) - pct(inproc_lat, 50), 4),
            "client_minus_floor_p50_ms": round(pct(client_lat, 50) - floor["p50"], 4),
            "raw_minus_floor_p50_ms": round(pct(raw_lat, 50) - floor["p50"], 4),
            "zenoh_echo_floor_ms": floor,
            "e2e_raw_no_fast_path_ms": summary(workers_lat) if workers_lat else None,
            "first_pass_unreachable_ms": bound,
            "service_path": path,
        },
        "batch": {
            "one_worker": b1,
            "two_workers": b2,
            "speedup": round(speedup, 3),
            "speedup_raw": round(speedup_raw, 3),
        },
        "validation_us_per_message": validation_cost(),
    }
    s = result["single"]
    print(f"model {args.model}, {args.n} single solves (same targets, rng_seed = index)")
    print(f"{'':28s} {'p50':>9s} {'p95':>9s} {'p99':>9s}  success")
    for label, key, ok in (
        ("in-process IKSolver [ms]", "in_process_ms", s["in_process_success"]),
        ("e2e ik_client [ms]", "e2e_client_ms", s["e2e_client_success"]),
        ("e2e raw zenoh+msgpack [ms]", "e2e_raw_zenoh_ms", None),
        ("solve inside service [ms]", "service_solve_ms", None),
        ("zenoh echo floor [ms]", "zenoh_echo_floor_ms", None),
        ("e2e raw, --no-fast-path [ms]", "e2e_raw_no_fast_path_ms", None),
    ):
        row = s[key]
        if row is None:
            continue
        tail = f"  {100 * ok:.1f}%" if ok is not None else ""
        print(f"{label:28s} {row['p50']:9.3f} {row['p95']:9.3f} {row['p99']:9.3f}{tail}")
    over, over_raw = s["overhead_p50_ms"], s["overhead_p50_raw_ms"]
    print(f"p50 overhead: {over:.3f} ms (client lib), {over_raw:.3f} ms (raw)")
    print(
        f"p50 above the zenoh floor: {s['client_minus_floor_p50_ms']:.3f} ms (IKClient), "
        f"{s['raw_minus_floor_p50_ms']:.3f} ms (bare querier); target: IKClient <= 0.1 ms"
    )
    print(
        f"batch of {args.batch}: 1 worker {b1['wall_s']:.3f} s ({b1['solves_per_s']:.0f}/s), "
        f"2 workers {b2['wall_s']:.3f} s ({b2['solves_per_s']:.0f}/s), speed-up {speedup:.2f}x "
        "(ik_client)"
    )
    print(
        f"{'':15s} 1 worker {b1['raw_wall_s']:.3f} s, 2 workers {b2['raw_wall_s']:.3f} s, "
        f"speed-up {speedup_raw:.2f}x (bare zenoh querier + msgpack)"
    )
    for k in ("plain", "record"):
        b = bound[k]
        print(
            f"first pass on an unreachable target ({k}, {b['attempts']} attempts): "
            f"p50 {b['p50']:.3f} p99 {b['p99']:.3f} max {b['max']:.3f} ms (GIL held)"
        )
    sp50, fp50 = path["on_solve_ms"]["p50"], path["first_pass_solve_ms"]["p50"]
    print(
        f"service path in-process ({path['n']} first-pass solves): on_solve p50 {sp50:.3f} ms,"
        f" the solve alone {fp50:.3f} ms: own share {path['overhead_p50_ms']:.3f} ms"
    )
    print("validation us/message:", result["validation_us_per_message"])
    print(json.dumps(result))
    if args.json_out:
        Path(args.json_out).write_text(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())

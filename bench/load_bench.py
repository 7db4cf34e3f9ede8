"""Load benchmark of the service: many clients, nothing lost or doubled, memory flat, fair latency.

One ``ik-service`` (default workers: one per core; panda only), then client *processes*, each a
plain zenoh session that behaves like ``IKClient`` (a querier, ``source_info`` on every query, the
liveliness token ``ik/v1/alive/client/<zid>``) sending single solves of random reachable panda
targets (FK of random configurations), one at a time (``--rate 0``) or at a fixed rate. For every
query the client collects *every* reply until the query ends and matches it to the query's
``request_id``: exactly one reply with the right id counts as replied; none is lost, more than one
doubled.

Phases (``--duration`` seconds each, after a ``--warmup`` with the same load):

1. ``singles``: ``--clients`` clients.
2. ``singles+batches``: the same, plus one client sending worst-case batches one after the other:
   the largest the limits allow (targets x ``timeout_ms`` = ``max_work_ms``), of unreachable
   targets (3 m away), so every target spends its whole budget: alternately *wide* (``max_batch``
   targets of ``max_work_ms / max_batch`` ms) and *long* (``max_work_ms / max_timeout_ms`` targets
   of ``max_timeout_ms``), with the service's default limits. Each batch gives ``deadline_ms`` =
   the time left in the phase, so it ends with the phase (``--no-deadline``: not, for a service
   that predates the field); its reply is matched like the others'.

RSS (VmRSS) of the service and its workers is read after the warm-up and at the end of each phase.

    python bench/load_bench.py [--clients 16] [--duration 60] [--warmup 5] [--rate 0]
        [--workers N] [--service-arg=--chunk-ms=10 ...] [--no-deadline] [--json-out FILE]

Prints a table, then one JSON object.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import msgpack
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
SOLVE = "ik/v1/panda/svc/solve"
FAR = {"position": [3.0, 0.0, 0.5], "orientation": [1, 0, 0, 0]}
P99_TARGET_MS = 50.0
START_DELAY_S = 2.0
"""Client processes start sending together, this long after they are spawned [s]."""
RSS_GROWTH_LIMIT = 0.10


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def rss_kb(pid: int) -> int:
    """Resident set size of a process [kB] (Linux /proc)."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    return 0


def pct(values: list[float], q: float) -> float:
    return round(float(np.percentile(np.asarray(values), q)), 3) if values else float("nan")


# -- client processes ---------------------------------------------------------------------------


def _session(endpoint: str) -> Any:
    import zenoh

    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("listen/endpoints", "[]")
    conf.insert_json5("scouting/multicast/enabled", "false")
    return zenoh.open(conf)


class _Asker:
    """Queries like ``IKClient``: one querier, ``source_info``, a liveliness token."""

    def __init__(self, endpoint: str, timeout_s: float) -> None:
        import zenoh

        self.zenoh = zenoh
        self.z = _session(endpoint)
        self.token = self.z.liveliness().declare_token(f"ik/v1/alive/client/{self.z.zid()}")
        self.q = self.z.declare_querier(
            SOLVE,
            target=zenoh.QueryTarget.BEST_MATCHING,
            consolidation=zenoh.ConsolidationMode.NONE,
            timeout=timeout_s,
            express=True,
        )
        self.source = self.q.id
        self.sn = 0
        self.stats = {"sent": 0, "replied": 0, "lost": 0, "doubled": 0, "wrong_id": 0}
        self.errors: dict[str, int] = {}

    def ask(self, body: dict[str, Any], rid: str) -> tuple[float, dict[str, Any] | None]:
        """Send one request; latency to its first reply [ms] and that reply (None if lost)."""
        self.sn += 1
        payload = msgpack.packb({"v": 1, "request_id": rid, **body})
        self.stats["sent"] += 1
        t0 = time.perf_counter()
        first: dict[str, Any] | None = None
        latency = float("nan")
        n = 0
        info = self.zenoh.SourceInfo(self.source, self.sn)
        for reply in self.q.get(payload=payload, source_info=info):
            if reply.ok is None:
                continue  # zenoh's own timeout marker
            if n == 0:
                latency = (time.perf_counter() - t0) * 1e3
            n += 1
            r = msgpack.unpackb(reply.ok.payload.to_bytes(), raw=False)
            if r.get("request_id") != rid:
                self.stats["wrong_id"] += 1
            elif first is None:
                first = r
        if n == 0:
            self.stats["lost"] += 1
        elif n > 1:
            self.stats["doubled"] += 1
        elif first is not None:
            self.stats["replied"] += 1
            name = str(first.get("error_name"))
            if name == "TIMED_OUT" and "solution" not in first:
                name = "TIMED_OUT (not started)"
            self.errors[name] = self.errors.get(name, 0) + 1
        return latency, first

    def close(self) -> None:
        self.q.undeclare()
        self.token.undeclare()
        self.z.close()


def single_client(
    index: int,
    endpoint: str,
    targets: list[dict[str, Any]],
    start_at: float,
    duration: float,
    rate: float,
    out: Any,
) -> None:
    """One client process: single solves until ``start_at + duration`` (wall clock)."""
    asker = _Asker(endpoint, timeout_s=10.0)
    lat: list[float] = []
    while time.time() < start_at:
        time.sleep(0.001)
    end = start_at + duration
    k = 0
    next_t = time.perf_counter()
    while time.time() < end:
        t = targets[k % len(targets)]
        latency, r = asker.ask({"target": t, "rng_seed": k}, f"c{index}-{k}")
        if r is not None:
            lat.append(latency)
        k += 1
        if rate > 0:
            next_t += 1.0 / rate
            pause = next_t - time.perf_counter()
            if pause > 0:
                time.sleep(pause)
    asker.close()
    out.put({"role": "single", "index": index, **asker.stats, "errors": asker.errors, "lat": lat})


def batch_client(
    endpoint: str,
    limits: dict[str, float],
    start_at: float,
    duration: float,
    deadline: bool,
    out: Any,
) -> None:
    """The worst-case batch client: the largest batches the limits allow, one after the other."""
    max_work, max_batch, max_timeout = (
        limits["max_work_ms"],
        int(limits["max_batch"]),
        limits["max_timeout_ms"],
    )
    shapes = [
        ("wide", max_batch, max_work / max_batch),
        ("long", max(1, int(max_work // max_timeout)), max_timeout),
    ]
    asker = _Asker(endpoint, timeout_s=duration + 30.0)
    while time.time() < start_at:
        time.sleep(0.001)
    end = start_at + duration
    batches = []
    k = 0
    while True:
        left_ms = (end - time.time()) * 1e3
        name, n, timeout_ms = shapes[k % len(shapes)]
        if left_ms < timeout_ms + 100:
            break
        body: dict[str, Any] = {
            "targets": [FAR] * n,
            "timeout_ms": timeout_ms,
            "max_restarts": 1_000_000,
        }
        if deadline:
            body["deadline_ms"] = left_ms
        latency, r = asker.ask(body, f"batch-{k}")
        row: dict[str, Any] = {"shape": name, "targets": n, "timeout_ms": timeout_ms}
        if r is not None:
            results = r.get("results", [])
            row.update(
                error=r["error_name"],
                wall_s=round(latency / 1e3, 2),
                results=len(results),
                started=sum(1 for x in results if "solution" in x),
            )
        batches.append(row)
        k += 1
    asker.close()
    out.put({"role": "batch", **asker.stats, "errors": asker.errors, "batches": batches})


# -- orchestration ------------------------------------------------------------------------------


class Service:
    def __init__(self, workers: int | None, extra: list[str]) -> None:
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.log = Path(tempfile.mkstemp(prefix="ik-load-", suffix=".log")[1])
        args = [sys.executable, "-m", "ik_service.wire.main", "--listen", self.endpoint,
                "--models", "panda", "--log-level", "info", "--no-data-dir"]  # fmt: skip
        if workers is not None:
            args += ["--workers", str(workers)]
        args += extra
        self.file = open(self.log, "wb")
        self.proc = subprocess.Popen(args, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=self.file)

    def records(self) -> list[dict[str, Any]]:
        out = []
        for line in self.log.read_text(errors="replace").splitlines():
            try:
                out.append(json.loads(line))
            except json.JSONDecodeError:
                continue
        return out

    def wait_ready(self, timeout: float = 180.0) -> dict[str, Any]:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"ik-service exited:\n{self.log.read_text()[-3000:]}")
            recs = self.records()
            if any(r.get("msg") == "ready" for r in recs):
                return next(r for r in recs if r.get("msg") == "service up")
            time.sleep(0.1)
        raise RuntimeError("ik-service not ready")

    def pids(self) -> list[int]:
        """The service and its current workers."""
        workers: list[int] = []
        for r in self.records():
            if r.get("msg") in ("service up", "worker restarted"):
                workers = list(r["worker_pids"])
        return [self.proc.pid, *workers]

    def rss(self) -> dict[str, Any]:
        per = {str(p): rss_kb(p) for p in self.pids()}
        return {"total_mb": round(sum(per.values()) / 1024, 1), "per_pid_kb": per}

    def stop(self) -> None:
        self.proc.send_signal(signal.SIGTERM)
        try:
            self.proc.wait(timeout=60)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(timeout=10)
        self.file.close()
        self.log.unlink(missing_ok=True)


def make_targets(n: int, seed: int) -> list[dict[str, Any]]:
    from ik_service.models import Registry
    from ik_service.solver import pose_to_lists

    robot = Registry.with_presets(["panda"]).get("panda")
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        p, q = pose_to_lists(robot.fk(robot.random_values(rng)))
        out.append({"position": p, "orientation": q})
    return out


def run_phase(
    svc: Service,
    targets: list[list[dict[str, Any]]],
    duration: float,
    rate: float,
    limits: dict[str, float] | None,
    deadline: bool = True,
) -> dict[str, Any]:
    ctx = mp.get_context("spawn")
    out = ctx.Queue()
    start_at = time.time() + START_DELAY_S  # every process connected by then
    procs = [
        ctx.Process(target=single_client, args=(i, svc.endpoint, t, start_at, duration, rate, out))
        for i, t in enumerate(targets)
    ]
    if limits is not None:
        procs.append(
            ctx.Process(
                target=batch_client,
                args=(svc.endpoint, limits, start_at, duration, deadline, out),
            )
        )
    for p in procs:
        p.start()
    rows = [out.get(timeout=duration + 120) for _ in procs]
    for p in procs:
        p.join(timeout=30)
    singles = [r for r in rows if r["role"] == "single"]
    lat = [x for r in singles for x in r["lat"]]
    keys = ("sent", "replied", "lost", "doubled", "wrong_id")
    errors: dict[str, int] = {}
    for r in singles:
        for k, v in r["errors"].items():
            errors[k] = errors.get(k, 0) + v
    result: dict[str, Any] = {
        "clients": len(singles),
        "duration_s": duration,
        "singles": {k: sum(r[k] for r in singles) for k in keys},
        "errors": errors,
        "queries_per_s": round(sum(r["sent"] for r in singles) / duration, 1),
        "latency_ms": {
            "p50": pct(lat, 50),
            "p90": pct(lat, 90),
            "p99": pct(lat, 99),
            "max": round(max(lat), 3) if lat else float("nan"),
        },
    }
    batch = next((r for r in rows if r["role"] == "batch"), None)
    if batch is not None:
        result["batch_client"] = {k: batch[k] for k in keys}
        result["batches"] = batch["batches"]
    return result


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--clients", type=int, default=16)
    p.add_argument("--duration", type=float, default=60.0, help="seconds per phase")
    p.add_argument("--warmup", type=float, default=5.0, help="seconds of load before measuring")
    p.add_argument("--rate", type=float, default=0.0, help="queries/s per client (0: back to back)")
    p.add_argument("--workers", type=int, help="service workers (default: the service's)")
    p.add_argument("--seed", type=int, default=21)
    p.add_argument(
        "--no-deadline",
        dest="deadline",
        action="store_false",
        help="batches without deadline_ms (for services that do not know the field)",
    )
    p.add_argument(
        "--service-arg",
        action="append",
        default=[],
        metavar="ARG",
        help="extra ik-service argument (repeatable), e.g. --service-arg=--chunk-ms=10",
    )
    p.add_argument("--json-out")
    args = p.parse_args()

    from ik_service.wire.config import Limits

    lim = Limits()
    limits = {
        "max_work_ms": getattr(lim, "max_work_ms", 60_000.0),
        "max_batch": lim.max_batch,
        "max_timeout_ms": lim.max_timeout_ms,
    }
    targets = [make_targets(300, args.seed + i) for i in range(args.clients)]
    svc = Service(args.workers, args.service_arg)
    try:
        up = svc.wait_ready()
        rss_ready = svc.rss()
        run_phase(svc, targets, args.warmup, args.rate, limits, args.deadline)  # not reported
        rss_start = svc.rss()
        phase1 = run_phase(svc, targets, args.duration, args.rate, None)
        rss_mid = svc.rss()
        phase2 = run_phase(svc, targets, args.duration, args.rate, limits, args.deadline)
        rss_end = svc.rss()
        restarts = sum(1 for r in svc.records() if r.get("msg") == "worker restarted")
    finally:
        svc.stop()
    growth = (rss_end["total_mb"] - rss_start["total_mb"]) / rss_start["total_mb"]
    ok = {
        "nothing_lost_or_doubled": all(
            ph[k]["lost"] == ph[k]["doubled"] == ph[k]["wrong_id"] == 0
            and ph[k]["sent"] == ph[k]["replied"]
            for ph in (phase1, phase2)
            for k in ("singles", "batch_client")
            if k in ph
        ),
        "rss_growth_under_10pct": growth < RSS_GROWTH_LIMIT,
        "p99_under_50ms_with_batches": phase2["latency_ms"]["p99"] < P99_TARGET_MS,
    }
    out = {
        "workers": up["workers"],
        "clients": args.clients,
        "rate_per_client": args.rate,
        "duration_s": args.duration,
        "limits": limits,
        "rss_mb": {
            "ready": rss_ready["total_mb"],
            "start": rss_start["total_mb"],
            "after_singles": rss_mid["total_mb"],
            "end": rss_end["total_mb"],
            "growth": round(growth, 4),
            "per_pid_kb": {  # the service first, then its workers
                "start": rss_start["per_pid_kb"],
                "end": rss_end["per_pid_kb"],
            },
        },
        "worker_restarts": restarts,
        "singles": phase1,
        "singles+batches": phase2,
        "ok": ok,
    }
    print(f"ik-service, {up['workers']} workers; {args.clients} clients, {args.duration:g} s/phase")
    print(f"{'phase':<18} {'sent':>7} {'replied':>7} {'lost':>5} {'dup':>4} {'q/s':>7} "
          f"{'p50 ms':>7} {'p90 ms':>7} {'p99 ms':>7} {'max ms':>8}")  # fmt: skip
    for name, ph in (("singles", phase1), ("singles+batches", phase2)):
        s, lat = ph["singles"], ph["latency_ms"]
        print(f"{name:<18} {s['sent']:>7} {s['replied']:>7} {s['lost']:>5} {s['doubled']:>4} "
              f"{ph['queries_per_s']:>7} {lat['p50']:>7} {lat['p90']:>7} {lat['p99']:>7} "
              f"{lat['max']:>8}")  # fmt: skip
    b = phase2.get("batch_client", {})
    print(f"batch client: sent {b.get('sent')} replied {b.get('replied')} lost {b.get('lost')} "
          f"doubled {b.get('doubled')}; batches: {phase2.get('batches')}")  # fmt: skip
    r = out["rss_mb"]
    print(f"RSS service+workers [MB]: ready {r['ready']}, start {r['start']}, after singles "
          f"{r['after_singles']}, end {r['end']} (growth {100 * r['growth']:.1f} %)")  # fmt: skip
    print("checks:", ok)
    for ph in (phase1, phase2):
        ph.pop("lat", None)
    print(json.dumps(out))
    if args.json_out:
        Path(args.json_out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json_out).write_text(json.dumps(out, indent=1))
    return 0 if all(ok.values()) else 1


if __name__ == "__main__":
    sys.exit(main())

"""Scaling out: instances behind a router share a batch; one killed; a file of 10^6 streamed.

Real processes on loopback: a zenoh router (``ik_client.router``), ``ik-service`` instances in
client mode (``--mode client --connect ROUTER``, no listen endpoint) with ``--workers 1`` each,
and an ``IKClient`` in client mode.

- ``throughput``: one batch of ``--n`` panda targets through ``IKClient.solve_batch`` (spread over
  the instances' own keys) with one instance, then with two (the same run, the same targets;
  median of ``--repeats``); the ratio and each instance's share.
- ``kill``: two instances, ``solve_stream`` over the batch, SIGKILL of one when half the results
  are in; count, order (each solution's forward kinematics lands on its own target) and
  duplicates (none possible by construction, counted anyway from the shares).
- ``stream``: ``ik batch panda IN.npy OUT.npy`` over ``--stream-n`` targets with two instances;
  RSS of the ``ik`` process and of every service process (and its workers) sampled every
  ``--every`` seconds; growth after the first 10 %.

    python bench/scale_bench.py [--parts throughput,kill,stream] [--n 20000] [--stream-n 1000000]

Prints a table per part, then one JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from e2e_bench import free_port
from e2e_bench import make_targets as e2e_make_targets
from ik_client import IKClient
from ik_service.solver import pose_to_lists

ROOT = Path(__file__).resolve().parents[1]
PY = sys.executable


def rss_mb(pid: int) -> float:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return 0.0


def tree(pid: int) -> list[int]:
    """``pid`` and every descendant."""
    kids: dict[int, list[int]] = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            ppid = int(stat.read_text().rsplit(")", 1)[1].split()[1])
        except (OSError, ValueError, IndexError):
            continue
        kids.setdefault(ppid, []).append(int(stat.parent.name))
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        out.append(p)
        todo += kids.get(p, [])
    return out


def cpu_s(pid: int) -> float:
    """User + system CPU time of a process [s]."""
    try:
        f = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return 0.0
    return (int(f[11]) + int(f[12])) / os.sysconf("SC_CLK_TCK")


class Cluster:
    """A router and ``k`` client-mode instances of one worker each."""

    def __init__(self, k: int, tmp: Path) -> None:
        self.router_ep = f"tcp/127.0.0.1:{free_port()}"
        self.tmp = tmp
        self.router = subprocess.Popen(
            [PY, "-m", "ik_client.router", "--listen", self.router_ep],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        )  # fmt: skip
        self.instances: list[tuple[subprocess.Popen[bytes], Path]] = []
        for i in range(k):
            log = tmp / f"svc-{k}-{i}-{time.monotonic_ns()}.log"
            proc = subprocess.Popen(
                [PY, "-m", "ik_service.wire.main", "--mode", "client", "--connect",
                 self.router_ep, "--models", "panda", "--workers", "1", "--no-data-dir",
                 "--max-batch", "100000", "--max-queued-targets", "100000"],
                cwd=ROOT, stdout=subprocess.DEVNULL, stderr=log.open("wb"),
            )  # fmt: skip
            self.instances.append((proc, log))
        for proc, log in self.instances:
            deadline = time.monotonic() + 180
            while b'"msg": "ready"' not in log.read_bytes():
                if proc.poll() is not None or time.monotonic() > deadline:
                    raise RuntimeError(f"instance not ready: {log.read_text()[-2000:]}")
                time.sleep(0.05)

    def zid(self, i: int) -> str:
        for line in self.instances[i][1].read_text().splitlines():
            if '"service up"' in line:
                return str(json.loads(line)["zid"])
        return ""

    def client(self) -> IKClient:
        ik = IKClient(self.router_ep, mode="client", timeout=30.0).open()
        deadline = time.monotonic() + 30
        while len(ik.services()) < len(self.instances) and time.monotonic() < deadline:
            time.sleep(0.1)
        return ik

    def cpu(self) -> dict[str, float]:
        """CPU seconds so far: router, each instance's service process, its workers, client."""
        out = {"router": cpu_s(self.router.pid), "client": time.process_time()}
        for i, (proc, _) in enumerate(self.instances):
            procs = tree(proc.pid)
            out[f"service{i}"] = cpu_s(proc.pid)
            out[f"workers{i}"] = sum(cpu_s(p) for p in procs if p != proc.pid)
        return out

    def close(self) -> None:
        for proc, _ in self.instances:
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
        for proc, _ in self.instances:
            try:
                proc.wait(30)
            except subprocess.TimeoutExpired:
                proc.kill()
        self.router.send_signal(signal.SIGTERM)
        self.router.wait(30)


def make_targets(n: int, seed: int = 3) -> tuple[list[dict[str, Any]], Any]:
    return e2e_make_targets("panda", n, seed)


def in_order(results: list[Any], targets: list[dict[str, Any]], robot: Any) -> int:
    """How many solved results' forward kinematics miss their own target (0: in order)."""
    bad = 0
    for r, t in zip(results, targets, strict=True):
        if r.success:
            p, _ = pose_to_lists(robot.fk(np.asarray(r.positions)))
            bad += not np.allclose(p, t["position"], atol=1e-3)
    return bad


SPREAD: dict[str, Any] = {}
"""``chunk`` / ``in_flight`` for solve_batch and solve_stream (from the flags)."""


def part_throughput(targets: list[dict[str, Any]], repeats: int, tmp: Path) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k in (1, 2):
        cluster = Cluster(k, tmp)
        try:
            with cluster.client() as ik:
                ik.solve_batch("panda", targets[:1000], rng_seed=1)  # warm-up
                walls, shares, solved = [], {}, 0
                c0 = cluster.cpu()
                for _ in range(repeats):
                    t0 = time.perf_counter()
                    res = ik.solve_batch("panda", targets, rng_seed=1, spread=True, **SPREAD)
                    walls.append(time.perf_counter() - t0)
                    shares, solved = dict(ik.last_shares), sum(r.success for r in res)
                c1 = cluster.cpu()
                wall = statistics.median(walls)
                out[f"{k}x1"] = {
                    "wall_s": round(wall, 3), "all_wall_s": [round(w, 3) for w in walls],
                    "targets_per_s": round(len(targets) / wall, 1), "shares": shares,
                    "success_rate": round(solved / len(targets), 4),
                    "cpu_s_per_batch": {k: round((c1[k] - c0[k]) / repeats, 3) for k in c0},
                }  # fmt: skip
        finally:
            cluster.close()
    out["speedup"] = round(out["1x1"]["wall_s"] / out["2x1"]["wall_s"], 3)
    print(f"throughput, {len(targets)} panda targets (median of {repeats}):")
    for k in ("1x1", "2x1"):
        r = out[k]
        share = ", ".join(f"{z[:8]}: {n}" for z, n in r["shares"].items())
        print(f"  {k}: {r['wall_s']:.2f} s ({r['targets_per_s']:.0f}/s), success "
              f"{100 * r['success_rate']:.1f}%, shares {share}")  # fmt: skip
        print(f"       CPU s per batch: {r['cpu_s_per_batch']}")
    print(f"  speed-up 2x1 / 1x1: {out['speedup']:.2f}x")
    return out


def part_kill(targets: list[dict[str, Any]], robot: Any, tmp: Path) -> dict[str, Any]:
    cluster = Cluster(2, tmp)
    try:
        victim = cluster.zid(0)
        with cluster.client() as ik:
            stream = ik.solve_stream("panda", iter(targets), rng_seed=1, **SPREAD)
            results, killed_at = [], None
            t0 = time.perf_counter()
            for r in stream:
                results.append(r)
                if killed_at is None and len(results) >= len(targets) // 2:
                    killed_at = len(results)
                    cluster.instances[0][0].send_signal(signal.SIGKILL)
            wall = time.perf_counter() - t0
            shares = dict(stream.shares)
    finally:
        cluster.close()
    out = {
        "targets": len(targets), "results": len(results), "killed_at": killed_at,
        "killed": victim, "wall_s": round(wall, 3), "shares": shares,
        "answered_total": sum(shares.values()),
        "duplicates": sum(shares.values()) - len(results),
        "out_of_order": in_order(results, targets, robot),
        "success_rate": round(sum(r.success for r in results) / len(results), 4),
    }  # fmt: skip
    print(f"kill one of two after {killed_at} results: {out['results']}/{len(targets)} results "
          f"in {wall:.2f} s, duplicates {out['duplicates']}, out of order "
          f"{out['out_of_order']}, shares {shares}")  # fmt: skip
    return out


def part_stream(n: int, every: float, tmp: Path) -> dict[str, Any]:
    base, _ = make_targets(10_000, seed=5)
    arr = np.array([[*t["position"], *t["orientation"]] for t in base])
    src = tmp / "targets.npy"
    np.save(src, np.tile(arr, (n // len(arr) + 1, 1))[:n])
    out_path = tmp / "results.npy"
    cluster = Cluster(2, tmp)
    samples: list[dict[str, Any]] = []
    try:
        cmd = [PY, "-m", "ik_client.cli", "--mode", "client", "--connect", cluster.router_ep,
               "--timeout", "30", "batch", "panda", str(src), str(out_path), "--json"]  # fmt: skip
        t0 = time.monotonic()
        proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        stop = threading.Event()

        def sample() -> None:
            while not stop.wait(every):
                services = [sum(rss_mb(p) for p in tree(s.pid)) for s, _ in cluster.instances]
                samples.append({"t": round(time.monotonic() - t0, 1),
                                "client_mb": round(rss_mb(proc.pid), 1),
                                "services_mb": [round(x, 1) for x in services]})  # fmt: skip

        th = threading.Thread(target=sample, daemon=True)
        th.start()
        stdout, stderr = proc.communicate()
        stop.set()
        th.join()
        wall = time.monotonic() - t0
    finally:
        cluster.close()
    if proc.returncode != 0:
        raise RuntimeError(f"ik batch failed: {stderr.decode()[-2000:]}")
    summary = json.loads(stdout.decode().strip().splitlines()[-1])
    res = np.load(out_path, mmap_mode="r")
    after = [s for s in samples if s["t"] >= 0.1 * wall] or samples
    first = after[0]

    def growth(key: str, i: int | None = None) -> float:
        def v(s: dict[str, Any]) -> float:
            return float(s[key] if i is None else s[key][i])

        return round(100.0 * (max(v(s) for s in after) - v(first)) / max(v(first), 1e-9), 2)

    out = {
        "targets": n, "wall_s": round(wall, 1), "summary": summary,
        "rows_written": int(res.shape[0]), "rows_solved": int(res[:, 0].sum()),
        "client_rss_mb": {"at_10pct": first["client_mb"],
                          "max_after": max(s["client_mb"] for s in after),
                          "growth_pct": growth("client_mb")},
        "service_rss_mb": [{"at_10pct": first["services_mb"][i],
                            "max_after": max(s["services_mb"][i] for s in after),
                            "growth_pct": growth("services_mb", i)} for i in range(2)],
        "samples": samples,
    }  # fmt: skip
    c = out["client_rss_mb"]
    print(f"ik batch {n} targets: {wall:.0f} s ({summary['targets_per_s']:.0f}/s), success "
          f"{100 * summary['success_rate']:.1f}%, shares {summary['shares']}")  # fmt: skip
    print(f"  client RSS {c['at_10pct']:.0f} MB at 10% -> max {c['max_after']:.0f} MB "
          f"({c['growth_pct']:+.1f}%)")  # fmt: skip
    for i, s in enumerate(out["service_rss_mb"]):
        print(f"  instance {i} RSS (with worker) {s['at_10pct']:.0f} MB at 10% -> max "
              f"{s['max_after']:.0f} MB ({s['growth_pct']:+.1f}%)")  # fmt: skip
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--parts", default="throughput,kill,stream")
    ap.add_argument("--n", type=int, default=20_000, help="targets of the batch")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--stream-n", type=int, default=1_000_000)
    ap.add_argument("--every", type=float, default=2.0, help="RSS sampling period [s]")
    ap.add_argument("--chunk", type=int, help="targets per chunk (default: the client's)")
    ap.add_argument("--in-flight", type=int, help="chunks in flight per instance")
    ap.add_argument("--json-out")
    args = ap.parse_args()
    if args.chunk:
        SPREAD["chunk"] = args.chunk
    if args.in_flight:
        SPREAD["in_flight"] = args.in_flight
    parts = args.parts.split(",")
    tmp = Path(tempfile.mkdtemp(prefix="ik-scale-"))
    result: dict[str, Any] = {"load_avg": os.getloadavg(), "cpus": os.cpu_count()}
    if "throughput" in parts or "kill" in parts:
        targets, robot = make_targets(args.n)
    if "throughput" in parts:
        result["throughput"] = part_throughput(targets, args.repeats, tmp)
    if "kill" in parts:
        result["kill"] = part_kill(targets, robot, tmp)
    if "stream" in parts:
        result["stream"] = part_stream(args.stream_n, args.every, tmp)
    result["load_avg_end"] = os.getloadavg()
    print(json.dumps({k: v for k, v in result.items()}, default=str))
    if args.json_out:
        Path(args.json_out).write_text(json.dumps(result, indent=2, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
